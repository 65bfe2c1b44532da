"""The paper's environments as batched torch EnvBase classes, registered with gymnasium."""

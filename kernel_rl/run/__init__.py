"""A training run: its config (``config``), the parts built from it (``builders``), the loop
(``loop.run``) with its learners and callbacks, checkpoints, evaluation and plots."""

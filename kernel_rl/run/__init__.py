"""A training run: its config (``config``), the components built from it (``builders``,
``components``), the loop (``loop.run``) with its learners and callbacks, checkpoints,
evaluation and plots."""

"""One file per shipped checkpoint: how it was trained (`model.recipe`; docs/training.md)."""

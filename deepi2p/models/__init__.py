"""LightningModules and their swappable components."""

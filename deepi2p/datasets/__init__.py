"""Datasets (files -> sample dicts) and DataModules (splits, loaders)."""

"""Experiments on the paper's domains."""

"""Reproducible studies: each a function plus a ``asap reproduce`` entry, one results format."""

"""Rig backends: one module per URL scheme, each defining ``open_rig(url, **options)``."""

"""File input/output helpers: atomic writes, JSON, checksums."""

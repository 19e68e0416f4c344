"""Readers and writers of other projects' file formats (no store code: the stages do the conversion)."""

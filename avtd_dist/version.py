"""The version of avtd-dist: the one source (pyproject reads it; `avtd-dist --version` prints it)."""

__version__ = "0.1.0"

"""Thin command-line entry points: each module parses its options and calls the library in ``vo`` / ``models``."""

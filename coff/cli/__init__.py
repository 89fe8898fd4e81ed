"""Command-line entry points (`coff ...`)."""

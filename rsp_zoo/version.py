"""The package version: the single source, read by pyproject.toml and the Hub's user agent."""

__version__ = "0.1.0"

"""calm_viz: CALM (communication-aware remote estimation), its baselines and a viser dashboard."""

__version__ = "0.1.0"
"""The package's version (pyproject.toml reads it from here; ``calm-viz --version`` prints it)."""

"""The dashboard: a viser server (:mod:`calm_viz.app.server`) started by ``calm-viz serve``
(:mod:`calm_viz.cli.serve`)."""

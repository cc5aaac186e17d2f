"""Closed-loop evaluation: controllers compared on whole clips, plots, an HTML report."""

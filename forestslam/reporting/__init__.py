"""Reporting: plots, the HTML report, and the Rerun recording of a run."""

"""Prefect flows and the espada command line that chain the stages in tasks/."""

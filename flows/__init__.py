"""Prefect flows that read like the paper's algorithms. Flows call the stages in ``tasks/``."""

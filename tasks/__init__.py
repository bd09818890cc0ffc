"""Pipeline stages. Each module holds plain, testable functions and, at its bottom, the thin
Prefect ``@task`` wrappers that the flows in ``flows/`` call. Nothing here imports ``flows``."""

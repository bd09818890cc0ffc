"""Operations: the local Prefect server, deployments and schedules, curricula, benchmarks."""

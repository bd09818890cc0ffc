"""Benchmarks: each writes JSON (and Markdown/PNG) under results/ with the command, machine, versions and wall time."""

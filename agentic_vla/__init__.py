"""agentic-vla: online adaptation of Vision-Language-Action policies.

Domain components live here (environments, scripted experts, the policy, demonstration data,
critics and model-server clients); the pipeline stages live in ``tasks/``, the Prefect flows in
``flows/`` and the durable experience memory in ``memory_store/``.
"""

__version__ = "0.1.0"

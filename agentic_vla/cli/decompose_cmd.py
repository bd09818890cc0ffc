"""``agentic-vla decompose``: the sub-goals Adaptive Reward Synthesis would reward for an instruction."""

from __future__ import annotations

from agentic_vla.decomposers import BACKENDS, DecomposerConfig


def register(subparsers) -> None:
    defaults = DecomposerConfig()
    p = subparsers.add_parser("decompose", help="split an instruction into sub-goals (ARS)",
                              description="Decompose a manipulation instruction into sub-goals "
                                          "(text, skill, object, target) with one of the decomposer backends.")
    p.add_argument("instruction", help='e.g. "put the black bowl in the bottom drawer and close it"')
    p.add_argument("--backend", choices=BACKENDS, default=defaults.backend,
                   help="rule: embedded parser; llm: a model server; none / fixed3: the paper's baselines")
    p.add_argument("--url", default=defaults.url,
                   help="OpenAI-compatible base URL (vLLM :8000/v1, Ollama :11434/v1, llama.cpp :8080/v1)")
    p.add_argument("--model", default=defaults.model, help="model name as the server knows it (llm backend)")
    p.add_argument("--timeout", type=float, default=defaults.timeout_s, help="seconds to wait for the server")
    p.add_argument("--retries", type=int, default=defaults.max_retries, help="extra attempts after a failure")
    p.add_argument("--api-key-env", default=defaults.api_key_env,
                   help="NAME of the environment variable holding the server's API key (none by default)")
    p.add_argument("--no-fallback", action="store_true",
                   help="fail when the model server does, instead of using the rule-based parser")
    p.add_argument("--json", action="store_true", help="print the sub-goals as a JSON list")
    p.set_defaults(func=run)


def run(args) -> int:
    from agentic_vla.cli._common import print_json
    from agentic_vla.decomposers import make_decomposer
    from tasks.decompose import decompose_instruction

    config = DecomposerConfig(backend=args.backend, url=args.url, model=args.model, timeout_s=args.timeout,
                              max_retries=args.retries, api_key_env=args.api_key_env,
                              fallback=not args.no_fallback)
    decomposer = make_decomposer(config)
    subgoals = decompose_instruction(args.instruction, decomposer)
    if args.json:
        print_json([s.to_dict() for s in subgoals])
        return 0
    print(f"{len(subgoals)} sub-goals (from the {decomposer.last_source} decomposer):")
    width = max(len(s.skill) for s in subgoals)
    for k, s in enumerate(subgoals, 1):
        target = f"  -> {s.target}" if s.target else ""
        print(f"  {k}. {s.skill:<{width}}  {s.text}   [{s.object}{target}]")
    return 0

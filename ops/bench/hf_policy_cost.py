"""The Hugging Face policy backend (``hf_vla``) against TinyVLA: CPU cost per step, and adapter bytes.

    python -m ops.bench.hf_policy_cost [--out results/policies] [--repeats 15] [--ranks 8,16,32,64]

Part 1, ``policy_step_cost``: one batch of camera observations (84x84 agentview images, robosuite
Lift's objects) fed to TinyVLA (camera mode) and to ``hf_vla`` on a tiny random Llava
(``agentic_vla.policy.hf.tiny``: CLIP vision 1 layer, Llama 2 layers, hidden 32, vocabulary 320),
at batch 1 and 8, one torch thread. Timed: ``act`` (a rollout decision, sampling at T=1) and
``log_prob`` + backward (a GRPO update's forward and backward), median of ``--repeats`` calls after
two warm-up calls; per environment step divides a decision by the chunk's executed actions. The
tiny model's arithmetic is negligible, so the HF numbers are the protocol's overhead (processor,
transformers' forward machinery, peft, one forward per token in autoregressive decoding).

Part 2, ``adapter_store_size``: bytes of one Experience Memory entry for a Llama-2-7B-shaped
language model (OpenVLA's backbone: 32 layers, hidden 4096, MLP 11008, vocabulary 32064), from
shapes on the meta device: LoRA adapters (peft, ``all-linear``: q, k, v, o, gate, up, down) of
each rank against the full weights, in bfloat16 and float32. A weights file is a safetensors file
written by ``memory_store.blobs.encode``; its size is computed from the shapes by
``safetensors_size`` and checked here against ``encode``'s real output for the tiny model's
adapters and for the 7B-shaped rank-8 adapters (materialised as zeros).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import argparse
import json
import statistics
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import torch

from ops.bench.common import BenchmarkRecord

SEED = 0
LLAMA2_7B = dict(vocab_size=32064, hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                 num_attention_heads=32, num_key_value_heads=32, max_position_embeddings=4096)
_DTYPE_NAMES = {torch.bfloat16: "BF16", torch.float32: "F32", torch.float16: "F16"}


def _versions() -> dict:
    return {name: metadata.version(name) for name in ("transformers", "peft", "tokenizers", "accelerate")}


def _batch(batch_size: int, seed: int):
    from agentic_vla.policy import collate

    rng = np.random.default_rng(seed)
    observations = [{"proprio": rng.normal(size=9).astype(np.float32),
                     "object_poses": rng.normal(size=(1, 14)).astype(np.float32),
                     "agentview_image": rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)} for _ in range(batch_size)]
    return collate(observations, [["cube"]] * batch_size, ["lift the cube"] * batch_size,
                   image_keys=("agentview_image",))


def _median_ms(fn, repeats: int) -> float:
    for _ in range(2):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return round(statistics.median(times) * 1e3, 2)


def step_cost(repeats: int, batch_sizes: list[int]) -> tuple[list[dict], dict]:
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from agentic_vla.policy.hf.tiny import build_tiny_llava

    torch.manual_seed(SEED)
    base = build_tiny_llava(Path(tempfile.mkdtemp(prefix="hf-bench-")) / "llava", seed=SEED)
    policies = {
        "TinyVLA (camera, chunk 8, parallel)": make_policy(TinyVLAConfig(use_images=True, image_keys=("agentview_image",))),
        "hf_vla tiny Llava (chunk 8, parallel)": make_policy({"type": "hf_vla", "base_path": str(base), "lora_rank": 8,
                                                              "decoding": "parallel", "chunk_size": 8, "n_action_steps": 8}),
        "hf_vla tiny Llava (chunk 1, autoregressive: OpenVLA)": make_policy({"type": "hf_vla", "base_path": str(base),
                                                                              "lora_rank": 8}),
        "hf_vla tiny Llava (chunk 8, autoregressive)": make_policy({"type": "hf_vla", "base_path": str(base), "lora_rank": 8,
                                                                    "chunk_size": 8, "n_action_steps": 8}),
    }
    rows = []
    for name, policy in policies.items():
        policy.eval()
        trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
        total = sum(p.numel() for p in policy.parameters())
        for batch_size in batch_sizes:
            batch = _batch(batch_size, SEED)
            generators = [torch.Generator().manual_seed(SEED + i) for i in range(batch_size)]
            tokens = policy.act(batch, generator=generators).tokens

            def update():
                policy.zero_grad(set_to_none=True)
                policy.log_prob(batch, tokens).sum().backward()

            load_before = os.getloadavg()[0]
            act_ms = _median_ms(lambda: policy.act(batch, generator=generators), repeats)
            update_ms = _median_ms(update, repeats)
            steps = policy.config.n_action_steps
            rows.append({"policy": name, "batch": batch_size, "chunk": policy.config.chunk_size,
                         "executed_actions_per_decision": steps, "act_ms": act_ms,
                         "act_ms_per_env_step": round(act_ms / steps, 2), "update_ms": update_ms,
                         "trainable_params": trainable, "total_params": total,
                         "load_average_1min": round((load_before + os.getloadavg()[0]) / 2, 2)})
            print(rows[-1], flush=True)
    return rows, {"tiny_base": "build_tiny_llava(vocab_size=320, hidden=32, layers=2, image_size=16, patch=8)",
                  "image": "84x84 uint8, one camera (agentview_image)", "temperature": 1.0}


def safetensors_size(specs: list[tuple[str, list[int], torch.dtype]], metadata_: dict | None = None) -> int:
    """Bytes of a safetensors file holding tensors of these (name, shape, dtype), from shapes alone:
    8-byte header length, the JSON header padded to a multiple of 8, then the data."""
    header: dict = {}
    if metadata_:
        header["__metadata__"] = metadata_
    offset = 0
    # safetensors orders tensors by descending alignment (dtype size), then by name
    for name, shape, dtype in sorted(specs, key=lambda s: (-torch.empty(0, dtype=s[2]).element_size(), s[0])):
        size = int(np.prod(shape)) * torch.empty(0, dtype=dtype).element_size()
        header[name] = {"dtype": _DTYPE_NAMES[dtype], "shape": list(shape), "data_offsets": [offset, offset + size]}
        offset += size
    text = json.dumps(header, separators=(",", ":")).encode()
    return 8 + len(text) + (-len(text)) % 8 + offset


def _store_metadata(names: list[str]) -> dict:
    from memory_store.blobs import _HEADER_KEY, FORMAT

    return {_HEADER_KEY: json.dumps({"format": FORMAT, "names": names, "base": None}, sort_keys=True)}


def _entry_bytes(specs) -> int:
    return safetensors_size(specs, _store_metadata([name for name, _, _ in specs]))


def _encoded_bytes(specs) -> int:
    from memory_store.blobs import encode

    tensors = {name: torch.zeros(shape, dtype=dtype) for name, shape, dtype in specs}
    return len(encode(tensors, list(tensors), base=None))


def adapter_sizes(ranks: list[int]) -> tuple[dict, dict]:
    from peft import LoraConfig, get_peft_model
    from transformers import LlamaConfig, LlamaForCausalLM

    with torch.device("meta"):
        model = LlamaForCausalLM(LlamaConfig(**LLAMA2_7B))
    full = [(name, list(t.shape)) for name, t in model.state_dict().items()]
    full_params = sum(int(np.prod(s)) for _, s in full)
    out = {"model": "Llama-2-7B shapes (OpenVLA's language model), meta device", "config": LLAMA2_7B,
           "full_params": full_params, "full": {}, "adapters": {}}
    for dtype in (torch.bfloat16, torch.float32):
        out["full"][str(dtype).removeprefix("torch.")] = _entry_bytes([(n, s, dtype) for n, s in full])
    checks = {}
    for rank in ranks:
        with torch.device("meta"):
            model = LlamaForCausalLM(LlamaConfig(**LLAMA2_7B))
            peft_model = get_peft_model(model, LoraConfig(r=rank, lora_alpha=16, target_modules="all-linear"))
        prefix = "adapter@" + "0" * 16 + "."  # the policy's names carry a 16-hex-digit base fingerprint
        specs = [(prefix + n, list(p.shape)) for n, p in peft_model.named_parameters() if p.requires_grad]
        params = sum(int(np.prod(s)) for _, s in specs)
        row = {"params": params, "layers_adapted": len(specs) // 2}
        for dtype in (torch.bfloat16, torch.float32):
            key = str(dtype).removeprefix("torch.")
            size = _entry_bytes([(n, s, dtype) for n, s in specs])
            row[f"bytes_{key}"] = size
            row[f"fraction_of_full_{key}"] = size / out["full"][key]
        out["adapters"][rank] = row
        if rank == min(ranks):
            checks[f"7B rank {rank} bf16: computed vs encode()"] = (
                row["bytes_bfloat16"], _encoded_bytes([(n, s, torch.bfloat16) for n, s in specs]))
        del peft_model, model
    return out, checks


def tiny_adapter_check() -> dict:
    """The formula against a real store file: the tiny policy's adapters inserted into a SQLite store."""
    from agentic_vla.policy import make_policy
    from agentic_vla.policy.hf.tiny import build_tiny_llava
    from memory_store import EntryMetadata, MemoryStore

    folder = Path(tempfile.mkdtemp(prefix="hf-bench-store-"))
    policy = make_policy({"type": "hf_vla", "base_path": str(build_tiny_llava(folder / "llava")), "lora_rank": 8})
    state = policy.state_dict()
    specs = [(n, list(t.shape), t.dtype) for n, t in state.items()]
    with MemoryStore(folder / "memory") as store:
        entry_id = store.insert("lift the cube", np.eye(1, 8, dtype=np.float32)[0], state,
                                EntryMetadata(success_rate=1.0, iterations=1, complexity=1))
        stored = store.get(entry_id).weights.bytes  # the weights file's size, as the store recorded it
    return {"tiny rank 8 adapters: computed vs store file": (_entry_bytes(specs), stored)}


def _gib(n: int) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/policies")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--batches", default="1,8")
    parser.add_argument("--ranks", default="8,16,32,64")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    batch_sizes = [int(b) for b in args.batches.split(",")]
    ranks = [int(r) for r in args.ranks.split(",")]

    record = BenchmarkRecord("policy_step_cost", notes="one process, one torch thread, CPU only (no GPU here); "
                                                       "a shared 2-core machine: see load_average_1min per row")
    record.settings = {"repeats": args.repeats, "warmup_calls": 2, "batches": batch_sizes, "seed": SEED,
                       "torch_threads": 1, "hf_versions": _versions()}
    rows, settings = step_cost(args.repeats, batch_sizes)
    record.settings.update(settings)
    record.results["rows"] = rows
    lines = ["# Per-step CPU cost: hf_vla (tiny random Llava) vs TinyVLA, same batch", "",
             "One torch thread, CPU, median of the timed calls. `act`: one decision (a chunk) at T=1; per env step: "
             "divided by the actions a decision runs. `update`: `log_prob` + backward on the decision's tokens. "
             "No GPU run happened here.", "",
             "| policy | batch | act ms | act ms / env step | update ms | trainable / total params | load avg |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['batch']} | {r['act_ms']} | {r['act_ms_per_env_step']} | {r['update_ms']} | "
                     f"{r['trainable_params']:,} / {r['total_params']:,} | {r['load_average_1min']} |")
    record.write(out / "policy_step_cost.json", markdown="\n".join(lines) + "\n")

    record = BenchmarkRecord("adapter_store_size", notes="computed from shapes (meta device); sizes checked "
                                                         "against memory_store.blobs.encode and a real store file")
    record.settings = {"ranks": ranks, "target_modules": "all-linear", "seed": SEED, "hf_versions": _versions()}
    sizes, checks = adapter_sizes(ranks)
    checks.update(tiny_adapter_check())
    record.results = {**sizes, "size_checks": {k: {"computed": a, "actual": b, "equal": a == b} for k, (a, b) in checks.items()}}
    lines = ["# Experience Memory bytes per entry: LoRA adapters vs full weights, Llama-2-7B shapes", "",
             f"Full weights: {sizes['full_params']:,} parameters, {_gib(sizes['full']['bfloat16'])} in bfloat16, "
             f"{_gib(sizes['full']['float32'])} in float32 per entry. Adapters: peft `all-linear` "
             f"(q, k, v, o, gate, up, down in 32 layers), computed from shapes; OpenVLA's vision towers are not counted.",
             "", "| LoRA rank | adapter params | bytes / entry (bf16) | of full (bf16) | bytes / entry (fp32) | of full (fp32) |",
             "|---:|---:|---:|---:|---:|---:|"]
    for rank, row in sizes["adapters"].items():
        lines.append(f"| {rank} | {row['params']:,} | {row['bytes_bfloat16']:,} ({_gib(row['bytes_bfloat16'])}) | "
                     f"{row['fraction_of_full_bfloat16']:.2%} | {row['bytes_float32']:,} ({_gib(row['bytes_float32'])}) | "
                     f"{row['fraction_of_full_float32']:.2%} |")
    lines += ["", "Size formula checks (computed from shapes vs bytes actually written):", ""]
    lines += [f"- {k}: {a:,} vs {b:,} ({'equal' if a == b else 'DIFFERENT'})" for k, (a, b) in checks.items()]
    lines += ["", "The exact warm start of k entries is a rank k r adapter held in memory only; truncated back to "
              "rank r (the default) it is stored, when inserted, at the rank-r size above."]
    record.write(out / "adapter_store_size.json", markdown="\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

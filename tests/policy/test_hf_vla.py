"""The Hugging Face policy backend (``hf_vla``) on tiny randomly initialised transformers models:
OpenVLA's action scheme, exact log-probs, per-sample generators, LoRA-only training, adapter-only
checkpoints, and the Experience Memory's exact adapter warm start. Nothing is downloaded."""

import json

import numpy as np
import pytest

# The hf extra (ops/setup.sh installs it): no skip, so that CI cannot pass without running these.
import peft  # noqa: F401
import torch

from agentic_vla.errors import ConfigError
from agentic_vla.policy import collate, load_policy, make_policy
from memory_store.adapters import lora_delta, lora_pairs, mix_adapters_exact, truncate_lora


NORM = {"bridge": {"action": {"q01": [-0.5, -0.4, -0.3, -0.2, -0.1, -0.05, 0.0],
                              "q99": [0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 1.0],
                              "mask": [True, True, True, True, True, True, False]}}}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from agentic_vla.policy.hf.tiny import build_tiny_llava

    return str(build_tiny_llava(tmp_path_factory.mktemp("hf") / "llava"))


def _policy(base, **overrides):
    torch.manual_seed(0)
    policy = make_policy({"type": "hf_vla", "base_path": base, "lora_rank": 4, **overrides})
    with torch.no_grad():  # peft starts B at zero: give the adapters a delta so that they matter
        for name, p in policy.model.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.5)
    return policy


@pytest.fixture(scope="module")
def ar_policy(base):
    return _policy(base)


@pytest.fixture(scope="module")
def parallel_policy(base):
    return _policy(base, decoding="parallel", chunk_size=2, n_action_steps=2)


def _batch(n=3, seed=0, suggestions=None):
    rng = np.random.default_rng(seed)
    observations = [{"proprio": np.zeros(9, np.float32), "object_poses": np.zeros((1, 14), np.float32),
                     "agentview_image": rng.integers(0, 256, (20, 20, 3), dtype=np.uint8)} for _ in range(n)]
    instructions = ["lift the cube", "stack the red block", "pick up the cube and place it on the block"][:n]
    return collate(observations, [["cube"]] * n, instructions, suggestions or [None, "move the gripper left", None][:n])


@pytest.mark.parametrize("which", ["ar_policy", "parallel_policy"])
def test_act_log_probs_equal_recomputed_log_prob(request, which):
    """Ratio 1 at the first GRPO step: the rollout's log-probs are the update's."""
    policy, batch = request.getfixturevalue(which), _batch()
    gens = [torch.Generator().manual_seed(i) for i in range(3)]
    out = policy.act(batch, temperature=1.3, generator=gens)
    assert out.tokens.shape == out.log_probs.shape == (3, policy.config.chunk_size, 7)
    recomputed = policy.log_prob(batch, out.tokens, temperature=1.3)
    assert torch.allclose(recomputed, out.log_probs, atol=1e-5)
    assert recomputed.requires_grad


def test_bins_are_the_last_ids_and_their_probabilities_sum_to_one(parallel_policy):
    policy, batch = parallel_policy, _batch()
    log_probs = policy.token_log_probs(batch, temperature=0.7)
    assert torch.allclose(log_probs.exp().sum(-1), torch.ones(3, 2, 7), atol=1e-5)
    # The raw model's logits at the placeholders: bin b is vocabulary id V - 1 - b, nothing else counts.
    inputs = policy.encode(batch)
    ids = torch.cat([inputs["input_ids"], torch.full((3, 14), policy.placeholder_id)], 1)
    mask = torch.cat([inputs["attention_mask"], torch.ones(3, 14, dtype=torch.long)], 1)
    with torch.no_grad():
        raw = policy.model(input_ids=ids, attention_mask=mask, pixel_values=inputs["pixel_values"],
                           position_ids=(mask.cumsum(-1) - 1).clamp(min=0)).logits[:, -14:]
    V = policy.vocab_end
    expected = torch.log_softmax(raw[..., V - 256:V].flip(-1) / 0.7, -1).view(3, 2, 7, 256)
    assert torch.allclose(log_probs, expected, atol=1e-5)


@pytest.mark.parametrize("which", ["ar_policy", "parallel_policy"])
def test_greedy_is_the_argmax(request, which):
    policy, batch = request.getfixturevalue(which), _batch()
    out = policy.act(batch, greedy=True)
    # Autoregressive: each greedy token is the argmax given the greedy tokens before it.
    log_probs = policy.token_log_probs(batch, 1.0, out.tokens)
    assert torch.equal(out.tokens, log_probs.argmax(-1))
    assert torch.allclose(out.log_probs, log_probs.max(-1).values, atol=1e-5)


@pytest.mark.parametrize("which", ["ar_policy", "parallel_policy"])
def test_a_sample_ignores_its_batch_neighbours(request, which):
    policy = request.getfixturevalue(which)
    batch = _batch(3, suggestions=[None, "move the gripper left toward the red block", None])
    together = policy.act(batch, generator=[torch.Generator().manual_seed(10 + i) for i in range(3)])
    alone = policy.act(batch.select([2]), generator=[torch.Generator().manual_seed(12)])
    assert torch.equal(together.tokens[2], alone.tokens[0])
    assert torch.allclose(together.log_probs[2], alone.log_probs[0], atol=1e-5)
    other = policy.act(batch, generator=[torch.Generator().manual_seed(99 + i) for i in range(3)])
    assert not torch.equal(other.tokens, together.tokens)


def test_only_lora_parameters_get_gradients(parallel_policy):
    policy, batch = parallel_policy, _batch(2)
    policy.zero_grad(set_to_none=True)
    policy.log_prob(batch, torch.zeros(2, 2, 7, dtype=torch.long)).sum().backward()
    with_grad = [n for n, p in policy.named_parameters() if p.grad is not None]
    assert with_grad and all("lora_" in n for n in with_grad)
    assert all(not p.requires_grad for n, p in policy.named_parameters() if "lora_" not in n)
    policy.zero_grad(set_to_none=True)


def test_save_load_round_trip_is_exact_and_holds_no_base_weights(parallel_policy, tmp_path):
    from safetensors import safe_open

    policy, batch = parallel_policy, _batch()
    policy.save(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert config["type"] == "hf_vla" and config["base_fingerprint"] == policy.config.base_fingerprint
    with safe_open(str(tmp_path / "ckpt" / "adapter.safetensors"), "pt") as f:
        names = list(f.keys())
    assert names and all("lora_" in n and n.startswith("adapter@") for n in names)
    n_base = sum(p.numel() for n, p in policy.named_parameters() if "lora_" not in n)
    n_saved = sum(t.numel() for t in policy.state_dict().values())
    assert n_saved < n_base / 2
    loaded = load_policy(tmp_path / "ckpt")
    assert type(loaded) is type(policy)
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), loaded.state_dict().values()))
    assert torch.equal(loaded.token_log_probs(batch), policy.token_log_probs(batch))


def test_adapters_refuse_another_base(parallel_policy, tmp_path):
    import shutil

    from agentic_vla.policy.hf.tiny import build_tiny_llava

    parallel_policy.save(tmp_path / "ckpt")
    other = build_tiny_llava(tmp_path / "other", seed=1)
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps({**config, "base_path": str(other)}))
    with pytest.raises(ConfigError, match="fingerprint"):
        load_policy(tmp_path / "ckpt")
    shutil.rmtree(other)


def test_openvla_backbone_needs_the_explicit_remote_code_flag_and_reads_norm_stats(tmp_path):
    from agentic_vla.policy.hf.tiny import build_tiny_openvla

    folder = str(build_tiny_openvla(tmp_path / "openvla", NORM))
    with pytest.raises(ConfigError, match="trust_remote_code"):
        make_policy({"type": "hf_vla", "base_path": folder, "backbone": "openvla"})
    policy = make_policy({"type": "hf_vla", "base_path": folder, "backbone": "openvla", "trust_remote_code": True,
                          "lora_rank": 2})
    assert type(policy.model.get_base_model()).__name__ == "TinyOpenVLAForActionPrediction"
    assert policy.config.norm_stats["q99"] == NORM["bridge"]["action"]["q99"]
    # OpenVLA's decoding: bin b -> centre min(b, 254) of linspace(-1, 1, 256), then q01/q99, mask kept.
    centres = (np.linspace(-1, 1, 256)[:-1] + np.linspace(-1, 1, 256)[1:]) / 2
    bins = torch.tensor([[0, 100, 200, 254, 255, 17, 240]])
    expected = [0.5 * (centres[min(b, 254)] + 1) * (hi - lo) + lo
                for b, lo, hi in zip(bins[0].tolist(), NORM["bridge"]["action"]["q01"], NORM["bridge"]["action"]["q99"])]
    expected[6] = centres[240]
    assert np.allclose(policy.tokenizer.decode(bins)[0].numpy(), expected, atol=1e-6)
    inner = torch.tensor([[0, 100, 200, 254, 17, 240, 3]])  # 255 shares 254's centre
    assert torch.equal(policy.tokenizer.encode(policy.tokenizer.decode(inner)), inner)
    out = policy.act(_batch(1), greedy=True)
    assert out.actions.shape == (1, 1, 7)


def test_exact_adapter_mix_equals_the_weighted_sum_of_deltas():
    g = torch.Generator().manual_seed(0)
    ranks, weights = [4, 4, 2], [0.5, 0.3, 0.2]
    states = [{"l.lora_A.w": torch.randn(r, 12, generator=g), "l.lora_B.w": torch.randn(10, r, generator=g)}
              for r in ranks]
    mixed = mix_adapters_exact(states, weights)
    assert mixed["l.lora_A.w"].shape == (10, 12) and mixed["l.lora_B.w"].shape == (10, 10)
    expected = sum(w * lora_delta(s["l.lora_A.w"], s["l.lora_B.w"]) for w, s in zip(weights, states))
    assert torch.allclose(lora_delta(mixed["l.lora_A.w"], mixed["l.lora_B.w"]), expected, atol=1e-5)
    # Factor by factor is not the mixture: the reason for the exact form.
    naive = lora_delta(sum(w * s["l.lora_A.w"][:2] for w, s in zip(weights, states)),
                       sum(w * s["l.lora_B.w"][:, :2] for w, s in zip(weights, states)))
    assert not torch.allclose(naive, expected, atol=1e-2)
    assert lora_pairs({"x.weight": torch.zeros(2)}) is None and lora_pairs(states[0]) == {"l.lora_A.w": "l.lora_B.w"}


def test_svd_truncation_is_the_best_rank_r_and_reports_its_error():
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(8, 30, generator=g), torch.randn(20, 8, generator=g)
    new_a, new_b, error = truncate_lora(a, b, 3)
    delta = lora_delta(a, b)
    s = torch.linalg.svdvals(delta)
    assert new_a.shape == (3, 30) and new_b.shape == (20, 3)
    assert error == pytest.approx(float((s[3:] ** 2).sum().sqrt() / (s**2).sum().sqrt()), rel=1e-4)
    assert float((delta - lora_delta(new_a, new_b)).norm() / delta.norm()) == pytest.approx(error, rel=1e-3)
    assert truncate_lora(a[:2], b[:, :2], 3)[2] == pytest.approx(0.0, abs=1e-6)


def test_memory_warm_start_of_adapters_is_the_exact_mix(parallel_policy, tmp_path):
    """Real SQLite store: two adapter entries, the warm start's adapters are their delta mixture."""
    from memory_store import EntryMetadata, MemoryStore

    policy = parallel_policy
    first = {k: v.clone() for k, v in policy.state_dict().items()}
    second = {k: torch.randn_like(v) * 0.1 for k, v in first.items()}
    e1, e2 = np.zeros(8, np.float32), np.zeros(8, np.float32)
    e1[0], e2[0], e2[1] = 1.0, 0.8, 0.6
    query = np.array([0.9, 0.3] + [0.0] * 6, np.float32)
    with MemoryStore(tmp_path / "memory") as store:
        for emb, state in ((e1, first), (e2, second)):
            store.insert("lift the cube", emb, state, EntryMetadata(success_rate=1.0, iterations=1, complexity=1))
        ws = store.warm_start(query, k=2, tau=0.5, fingerprint=policy.state_dict())
    weights = dict(ws.neighbors)
    assert len(weights) == 2, ws.skipped
    w1, w2 = weights[1], weights[2]
    for a_name, b_name in lora_pairs(first).items():
        assert ws.state_dict[a_name].shape[0] == 2 * policy.config.lora_rank
        expected = w1 * lora_delta(first[a_name], first[b_name]) + w2 * lora_delta(second[a_name], second[b_name])
        assert torch.allclose(lora_delta(ws.state_dict[a_name], ws.state_dict[b_name]), expected, atol=1e-5)
    policy.load_state_dict(ws.state_dict)  # rank 2r -> r by SVD
    report = policy.last_warm_start_truncation
    assert report["layers"] == len(lora_pairs(first)) and 0 < report["max_relative_error"] < 1
    policy.load_state_dict(first)


def test_random_retrieval_mixes_adapters_as_deltas_too(parallel_policy, tmp_path):
    """The random-retrieval control averages the drawn entries' deltas B A, not their factors."""
    from memory_store import EntryMetadata, MemoryStore
    from tasks.retrieve import _random_mixture

    first = {k: v.clone() for k, v in parallel_policy.state_dict().items()}
    second = {k: torch.randn_like(v) * 0.1 for k, v in first.items()}
    with MemoryStore(tmp_path / "memory") as store:
        for n, state in enumerate((first, second)):
            emb = np.zeros(8, np.float32)
            emb[n] = 1.0
            store.insert("lift the cube", emb, state, EntryMetadata(success_rate=1.0, iterations=1, complexity=1))
        entries, weights, mixed = _random_mixture(store, parallel_policy, k=2, seed=0)
    assert len(entries) == 2 and weights == [0.5, 0.5]
    for a_name, b_name in lora_pairs(first).items():
        expected = 0.5 * lora_delta(first[a_name], first[b_name]) + 0.5 * lora_delta(second[a_name], second[b_name])
        assert torch.allclose(lora_delta(mixed[a_name], mixed[b_name]), expected, atol=1e-5)


def test_supervised_training_moves_the_adapters_only(base):
    """``train_supervised`` (teacher forcing for autoregressive decoding) on a toy camera demo."""
    from agentic_vla.policy.training import TrainConfig, train_supervised
    from policy_helpers import reach_demo

    policy = make_policy({"type": "hf_vla", "base_path": base, "lora_rank": 2})
    rng = np.random.default_rng(0)
    demo = reach_demo(rng, T=6)
    demo.obs["agentview_image"] = rng.integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)
    frozen = {n: p.detach().clone() for n, p in policy.named_parameters() if "lora_" not in n}
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    history = train_supervised(policy, [demo], TrainConfig(steps=3, batch_size=4, log_every=1, warmup_steps=1, lr=1e-2),
                               progress=False)
    assert len(history) == 3 and all(np.isfinite(h["loss"]) for h in history)
    assert any(not torch.equal(before[k], v) for k, v in policy.state_dict().items())
    assert all(torch.equal(p, frozen[n]) for n, p in policy.named_parameters() if "lora_" not in n)


def test_a_hub_name_is_refused_not_fetched(tmp_path):
    with pytest.raises(ConfigError, match="not a local model folder"):
        make_policy({"type": "hf_vla", "base_path": "openvla/openvla-7b"})

"""The paper's numbers, only where the paper states them; everything else is None.

Never fill in a number the paper does not state: a results file shows these next to the measured
values, and a made-up reference would be worse than none.
"""

from __future__ import annotations

# protocol -> what the paper states (None: not stated in the material this project works from)
PAPER_NUMBERS: dict[str, dict | None] = {
    "main": {"libero_10_full_minus_sft_points": 12.3,
             "note": "LIBERO-Long: the full method is +12.3 success points over the SFT base"},
    "oneshot": {"full_minus_sft_points": 28.5,
                "note": "one-shot SFT (1 demo per task): the full method is +28.5 success points over its SFT base"},
    "cross_task": {"direct_transfer_success": 0.0, "full_success": 0.312,
                   "note": "SFT on LIBERO-Long, adapted to LIBERO-Object without its demos: 0% -> 31.2%"},
    "efficiency": {"speedup_vs_binary": 2.4,
                   "note": "the full method converges 2.4x faster than binary-reward GRPO"},
    "ablation": None,
    "controls": None,
    "decomposition": None,
    "suggestions": None,
}


def paper_numbers(protocol: str) -> dict | None:
    return PAPER_NUMBERS.get(protocol)

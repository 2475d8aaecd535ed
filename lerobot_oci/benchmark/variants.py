"""The policies the benchmark compares: the paper's rows, its ablations and the switches beyond it.

Each variant is a set of `lerobot-train --policy.*` flags on top of the same OCI network, so a row differs
from OCI by exactly what its name says. Variants that rewrite the instruction take the MLLM backend from
the cell (the learned `tiny` model or the `sim` oracle); the ones with feature reuse need a backend with
an embedding, which rules out `sim`.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_oci.mllm import has_embedding


@dataclass(frozen=True)
class Variant:
    name: str
    label: str
    table: str
    """Which results table shows it: "paper" (Table I), "ablation" (Table II) or "beyond"."""
    flags: tuple[str, ...] = ()
    uses_mllm: bool = False
    feature_reuse: bool = False
    fixed_backend: str | None = None
    """A backend that is the point of the variant (BLIP-2), instead of the cell's."""
    caches_trunk: bool = True
    """Whether the frozen trunk's features can be memoised (not with random shifts)."""
    notes: str = ""

    def policy_flags(self, backend: str | None) -> list[str]:
        """What sets this variant apart from `--policy.type=oci`'s defaults (the method on the `tiny` MLLM, with
        feature reuse at the backend's width)."""
        flags = list(self.flags)
        if not self.uses_mllm:
            flags.append("--policy.augment_instruction=false")
        else:
            flags.append(f"--policy.mllm.backend={backend}")
            if not self.feature_reuse:
                flags.append("--policy.use_feature_reuse=false")
        if self.caches_trunk:
            flags.append("--policy.cache_image_features=true")
        return flags


_OCI = {"uses_mllm": True, "feature_reuse": True}

ACTION_CHUNKS = ("--policy.chunk_size=10", "--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01")
"""10-step action chunks, a new one each step, averaged with ACT's temporal ensembling (ACT's coefficient)."""

VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("plain", "Plain instruction", "paper", notes="the paper's baseline: the user's words only"),
        Variant(
            "r3m",
            "R3M-style",
            "paper",
            ("--policy.use_language=false", "--policy.image_token_grid=1"),
            notes="frozen pre-trained trunk, pooled image features and proprioception, no language",
        ),
        Variant(
            "blip2",
            "BLIP-2 variant",
            "paper",
            fixed_backend="blip2",
            notes="BLIP-2's embedding through feature reuse; BLIP-2 cannot ground, so the text stays plain",
            **_OCI,
        ),
        Variant("oci", "OCI", "paper", **_OCI),
        Variant(
            "oci_no_abs", "OCI w/o absolute positions", "ablation", ("--policy.use_absolute_position=false",), **_OCI
        ),
        Variant(
            "oci_no_rel", "OCI w/o relative positions", "ablation", ("--policy.use_relative_position=false",), **_OCI
        ),
        Variant("oci_no_fr", "OCI w/o feature reuse", "ablation", uses_mllm=True),
        Variant(
            "oci_chunks",
            "OCI + action chunks, temporal ensembling",
            "beyond",
            ACTION_CHUNKS,
            **_OCI,
        ),
        Variant(
            "oci_shift", "OCI + random shift (DrQ)", "beyond", ("--policy.random_shift=4",), caches_trunk=False, **_OCI
        ),
        Variant(
            "oci_box_tokens",
            "OCI + boxes as Fourier-encoded tokens",
            "beyond",
            ("--policy.box_tokens=true",),
            notes="the same boxes also reach the policy as numbers, one token per box, beside the text",
            **_OCI,
        ),
        Variant(
            "oci_lean",
            "OCI, MSC merged to head width",
            "beyond",
            ("--policy.msc_to_head_width=true",),
            notes="each rate group's MSC merges to its own heads' width: about half the training step",
            **_OCI,
        ),
        Variant(
            "oci_approach",
            "OCI + approach-weighted loss",
            "beyond",
            ("--policy.approach_loss_weight=3",),
            notes="the loss of each episode's first 10 frames (of ~37) weighs 3 times: where the position counts",
            **_OCI,
        ),
        Variant(
            "oci_fr_dropout",
            "OCI + feature-reuse dropout",
            "beyond",
            ("--policy.feature_reuse_dropout=0.3",),
            notes="each training sample's feature-reuse feature left out with probability 0.3, so the readout of "
            "image, text and state must act alone too; in moved/10 5.5 points under OCI over six seeds",
            **_OCI,
        ),
        Variant(
            "oci_last_stage",
            "OCI + fine-tuned last trunk stage",
            "beyond",
            ("--policy.finetune_last_stage=true",),
            **_OCI,
        ),
    )
}


def resolve_variants(names: list[str]) -> list[Variant]:
    unknown = [name for name in names if name not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown benchmark variant(s) {unknown}; choose from {sorted(VARIANTS)}")
    return [VARIANTS[name] for name in names]


def backends_for(variant: Variant, backends: list[str]) -> list[str | None]:
    """The backends a variant runs with: None without an MLLM, its own fixed one, or each of the budget's
    backends it can use (feature reuse needs an embedding)."""
    if not variant.uses_mllm:
        return [None]
    if variant.fixed_backend is not None:
        return [variant.fixed_backend]
    return [b for b in backends if not variant.feature_reuse or has_embedding(b)]

"""The benchmark's policy switches: camera choice, no language (R3M-style), the trunk's feature cache,
last-stage fine-tuning, DrQ random shift, ACT's temporal ensembling, the leaner MSC merges, the
approach-weighted loss and feature-reuse dropout."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY_MLLM, TINY_MLLM_WIDTH, raw_batch, tiny_config_kwargs

from lerobot_oci import OCIConfig, OCIPolicy, make_oci_pre_post_processors
from lerobot_oci.augmentation import random_shift
from lerobot_oci.benchmark.sensitivity import APPROACH_STEPS
from lerobot_oci.constants import OBS_MLLM_EMBEDDING
from lerobot_oci.envs.kitchen.constants import KITCHEN_FPS
from lerobot_oci.flags import FlagError

STATS = {
    "observation.state": {"mean": torch.zeros(9), "std": torch.ones(9)},
    "action": {"mean": torch.zeros(9), "std": torch.ones(9)},
}


def _policy(tiny_t5, **overrides) -> tuple[OCIPolicy, object]:
    torch.manual_seed(0)
    config = OCIConfig(**{**tiny_config_kwargs(tiny_t5), **overrides})
    preprocessor, _ = make_oci_pre_post_processors(config, STATS)
    return OCIPolicy(config), preprocessor


def test_cameras_keep_only_the_chosen_view(tiny_t5):
    policy, preprocessor = _policy(tiny_t5, cameras=["left"])
    assert policy.camera_keys == ["observation.images.left"]
    assert "observation.images.right" not in policy.config.input_features
    batch = preprocessor(raw_batch())
    without_right = {k: v for k, v in batch.items() if k != "observation.images.right"}
    torch.testing.assert_close(policy.predict_action_chunk(without_right), policy.predict_action_chunk(batch))
    with pytest.raises(ValueError, match=r"cameras \['observation.images.top'\] are not among the inputs"):
        _policy(tiny_t5, cameras=["top"])


def test_without_language_the_instruction_changes_nothing(tiny_t5):
    policy, preprocessor = _policy(tiny_t5, use_language=False)
    assert policy.text_encoder is None
    first = policy.predict_action_chunk(preprocessor(raw_batch(tasks=["open the microwave", "slide the door"])))
    second = policy.predict_action_chunk(preprocessor(raw_batch(tasks=["turn the knob", "flip the switch"])))
    torch.testing.assert_close(first, second, rtol=0, atol=0)


def test_feature_cache_gives_the_same_loss_and_skips_the_trunk(tiny_t5):
    cached, preprocessor = _policy(tiny_t5, cache_image_features=True)
    plain, _ = _policy(tiny_t5)
    calls = []
    cached.image_encoder.backbone.register_forward_hook(lambda *args: calls.append(1))
    batch = preprocessor(raw_batch())
    cached.train(), plain.train()
    for _ in range(3):
        torch.testing.assert_close(cached.forward(batch)[0], plain.forward(batch)[0])
    assert len(calls) == 1, "the second and third steps read the cached trunk features"
    cached.eval()
    cached.predict_action_chunk(batch)
    assert len(calls) == 2, "inference never reads the cache"
    with pytest.raises(ValueError, match="cannot be combined with freeze_image_encoder=false or random_shift"):
        OCIConfig(**tiny_config_kwargs(tiny_t5), cache_image_features=True, random_shift=4)


def test_finetune_last_stage_trains_only_that_stage(tiny_t5):
    policy, preprocessor = _policy(tiny_t5, finetune_last_stage=True, cache_image_features=True)
    backbone = policy.image_encoder.backbone
    trainable = {name for name, p in backbone.named_parameters() if p.requires_grad}
    assert trainable and all(name.startswith("model.layer4.") for name in trainable)
    loss, _ = policy.forward(preprocessor(raw_batch()))
    loss.backward()
    assert backbone.model.layer4[0].conv1.weight.grad.abs().sum() > 0
    assert backbone.model.layer3[0].conv1.weight.grad is None
    assert len(policy.get_optim_params()) == 2, "the last stage learns at optimizer_lr_backbone"


def test_random_shift_moves_each_image_by_at_most_pad_pixels():
    images = torch.rand(16, 3, 12, 12)
    shifted = random_shift(images, 2, torch.Generator().manual_seed(0))
    assert not torch.equal(shifted, images)
    for original, moved in zip(images, shifted, strict=True):
        found = [
            (dy, dx)
            for dy in range(-2, 3)
            for dx in range(-2, 3)
            if torch.equal(moved[:, 2:-2, 2:-2], original[:, 2 + dy : 10 + dy, 2 + dx : 10 + dx])
        ]
        assert found, "every shifted image is the original moved by an integer offset within the pad"


def test_random_shift_applies_in_training_only(tiny_t5):
    policy, preprocessor = _policy(tiny_t5, random_shift=4)
    batch = preprocessor(raw_batch())
    policy.eval()
    torch.testing.assert_close(policy.predict_action_chunk(batch), policy.predict_action_chunk(batch))
    policy.train()
    assert policy.forward(batch)[0] != policy.forward(batch)[0]


def test_temporal_ensembling_averages_the_chunks_predicted_for_a_step(tiny_t5):
    policy, preprocessor = _policy(tiny_t5, chunk_size=3, n_action_steps=1, temporal_ensemble_coeff=0.0)
    batches = [preprocessor(raw_batch(seed=seed)) for seed in range(3)]
    chunks = [policy.predict_action_chunk(b) for b in batches]
    policy.reset()
    actions = [policy.select_action(b) for b in batches]
    torch.testing.assert_close(actions[0], chunks[0][:, 0])
    torch.testing.assert_close(actions[2], (chunks[0][:, 2] + chunks[1][:, 1] + chunks[2][:, 0]) / 3)
    with pytest.raises(ValueError, match="needs n_action_steps=1"):
        OCIConfig(**tiny_config_kwargs(tiny_t5), chunk_size=3, n_action_steps=2, temporal_ensemble_coeff=0.01)


@pytest.mark.parametrize("msc_to_head_width", [False, True])
def test_msc_to_head_width_merges_each_rate_group_to_its_own_heads_width(tiny_t5, msc_to_head_width):
    """The tiny config: D' = 32 and rates (1, 2, 4, 8), so one head of width 32 / 4 = 8 per rate group. Each
    group's MSC merges a run of r tokens (r x 32 values) to 32 by default, to its head's 8 with the switch, and
    projects keys and values (2 x 8) from there; both readers of M (readout, feature reuse) follow it."""
    policy, _ = _policy(tiny_t5, msc_to_head_width=msc_to_head_width, **TINY_MLLM)
    _, plain = _policy(tiny_t5)  # the same tokens without an MLLM call: the test hands over the embedding
    merged = 8 if msc_to_head_width else 32
    for attention in (policy.readout.attention, policy.feature_reuse.block.attention):
        for rate, down, kv_proj in zip((1, 2, 4, 8), attention.downsample, attention.kv_proj, strict=True):
            assert down.merge[0].weight.shape == (merged, rate * 32)
            assert kv_proj.weight.shape == (2 * 8, merged)
    batch = plain(raw_batch())
    loss, _ = policy.forward({**batch, OBS_MLLM_EMBEDDING: torch.randn(2, TINY_MLLM_WIDTH)})
    loss.backward()
    assert all(down.merge[0].weight.grad.abs().sum() > 0 for down in policy.readout.attention.downsample)


def test_approach_loss_weight_weighs_the_frames_of_an_episodes_approach(tiny_t5):
    """Two frames, one in the approach (timestamp 0 s) and one after it (2 s): the loss is their weighted mean,
    each frame's own squared error weighed 3 : 1."""
    policy, preprocessor = _policy(tiny_t5, approach_loss_weight=3.0)
    batch = {**preprocessor(raw_batch()), "timestamp": torch.tensor([0.0, 2.0])}
    policy.eval()  # no dropout: the errors below are the ones the loss sees
    errors = ((policy.predict_action_chunk(batch)[:, 0] - batch["action"]) ** 2).mean(-1)
    loss, _ = policy.forward(batch)
    torch.testing.assert_close(loss, (3 * errors[0] + errors[1]) / 4)
    timeless = {k: v for k, v in batch.items() if k != "timestamp"}
    with pytest.raises(ValueError, match="needs each training frame's 'timestamp'"):
        policy.forward(timeless)
    uniform, _ = _policy(tiny_t5)
    uniform.eval()
    torch.testing.assert_close(uniform.forward(timeless)[0], errors.mean())


def test_the_default_approach_is_the_benchmarks_first_steps_of_a_kitchen_episode():
    """The loss weighs the frames that the box sensitivity calls the approach: frame i is at i / fps seconds."""
    frames = [i for i in range(100) if i / KITCHEN_FPS < OCIConfig.approach_seconds]
    assert frames == list(range(APPROACH_STEPS))


def test_feature_reuse_dropout_leaves_out_whole_rows_in_training_only(tiny_t5):
    """In training each row either keeps its feature-reuse feature, and predicts as at evaluation, or loses it, and
    then predicts the same whatever its embedding; about `feature_reuse_dropout` of the rows lose it. Evaluation
    reads every row's, as the paper's policy does."""
    policy, _ = _policy(tiny_t5, feature_reuse_dropout=0.3, **TINY_MLLM)
    _, plain = _policy(tiny_t5)  # the same tokens without an MLLM call: the test hands over the embeddings
    batch = plain(raw_batch(batch_size=200))
    first, second = (torch.randn(200, TINY_MLLM_WIDTH, generator=torch.Generator().manual_seed(s)) for s in (1, 2))
    with torch.no_grad():
        policy.eval()
        evaluated = policy._predict({**batch, OBS_MLLM_EMBEDDING: first})
        other = policy._predict({**batch, OBS_MLLM_EMBEDDING: second})
        policy.train()  # the tiny config has no other dropout: the rows differ only by the left-out feature
        trained = []
        for embedding in (first, second):
            torch.manual_seed(0)  # the same rows left out for both embeddings
            trained.append(policy._predict({**batch, OBS_MLLM_EMBEDDING: embedding}))
    assert not torch.equal(evaluated, other), "at evaluation every row reads its embedding"
    kept = (trained[0] == evaluated).flatten(1).all(1)
    dropped = (trained[0] == trained[1]).flatten(1).all(1)
    assert torch.equal(kept, ~dropped), "each row keeps the feature (as evaluated) or predicts without it"
    assert 0.2 < dropped.float().mean() < 0.4
    paper, _ = _policy(tiny_t5, **TINY_MLLM)
    paper.load_state_dict(policy.state_dict())
    torch.testing.assert_close(paper.predict_action_chunk({**batch, OBS_MLLM_EMBEDDING: first}), evaluated)


@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"feature_reuse_dropout": 1.0, **TINY_MLLM}, r"is 1.0; give a probability in \[0, 1\)"),
        ({"feature_reuse_dropout": 0.3}, "this policy has no feature reuse"),
    ],
)
def test_feature_reuse_dropout_refuses_a_setting_it_cannot_apply(tiny_t5, overrides, reason):
    with pytest.raises(FlagError, match=reason):
        OCIConfig(**{**tiny_config_kwargs(tiny_t5), **overrides})

"""OCIPolicy: checkpoints, the once-per-episode text features, feature reuse and clear errors."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from types import SimpleNamespace

import draccus
import pytest
import torch
from conftest import CAMERAS, TINY_MLLM, TINY_MLLM_WIDTH, features, raw_batch, tiny_config_kwargs
from lerobot.configs import PreTrainedConfig
from lerobot.optim import OptimizerConfig
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors

from lerobot_oci import OCIConfig, OCIPolicy, make_oci_pre_post_processors, modeling_oci
from lerobot_oci.constants import OBS_MLLM_EMBEDDING
from lerobot_oci.flags import FlagError
from lerobot_oci.memory import distinct_rows
from lerobot_oci.mllm import MLLMConfig

STATS = {
    "observation.state": {"mean": torch.full((9,), 0.5), "std": torch.full((9,), 2.0)},
    "action": {"mean": torch.full((9,), -0.3), "std": torch.full((9,), 3.0)},
}


def _policy(tiny_t5, **overrides) -> tuple[OCIPolicy, object, object]:
    torch.manual_seed(0)
    config = OCIConfig(**{**tiny_config_kwargs(tiny_t5), **overrides})
    preprocessor, postprocessor = make_oci_pre_post_processors(config, STATS)
    return OCIPolicy(config), preprocessor, postprocessor


def _feature_reuse_policy(tiny_t5, **overrides) -> tuple[OCIPolicy, object]:
    """OCI with feature reuse, and the plain pipeline's preprocessor: the same tokens and images, and no MLLM
    call, so each test hands the policy the embedding it wants."""
    policy, _, _ = _policy(tiny_t5, **TINY_MLLM, **overrides)
    plain, _ = make_oci_pre_post_processors(OCIConfig(**tiny_config_kwargs(tiny_t5)), STATS)
    return policy, plain


def _actions(policy, preprocessor, postprocessor, batch) -> torch.Tensor:
    policy.reset()
    return postprocessor(policy.select_action(preprocessor(dict(batch))))


def test_checkpoint_round_trip_gives_the_same_actions(tiny_t5, tmp_path):
    policy, preprocessor, postprocessor = _policy(tiny_t5, chunk_size=3, n_action_steps=2)
    with torch.no_grad():  # move every weight away from its initial value, so a lost weight shows
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.01)
    batch = raw_batch()
    before = _actions(policy, preprocessor, postprocessor, batch)

    policy.save_pretrained(tmp_path)
    preprocessor.save_pretrained(tmp_path)
    postprocessor.save_pretrained(tmp_path)
    loaded = OCIPolicy.from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    after = _actions(loaded, pre2, post2, batch)

    assert loaded.config.chunk_size == 3 and loaded.config.attention_rates == (1, 2, 4, 8)
    torch.testing.assert_close(after, before, rtol=0, atol=0)
    # The unnormaliser really applies the saved stats: actions are not in normalised units.
    normalised = loaded.select_action(pre2(dict(batch)))
    torch.testing.assert_close(postprocessor(normalised), normalised * 3.0 - 0.3)


def test_text_encoder_runs_once_per_episode(tiny_t5):
    policy, preprocessor, _ = _policy(tiny_t5)
    calls = []
    policy.text_encoder.model.register_forward_hook(lambda *args: calls.append(1))
    batch = raw_batch(tasks=["open the microwave", "turn on the light switch"])
    for episode in range(3):
        policy.reset()
        for _ in range(5):
            policy.select_action(preprocessor(dict(batch)))
        assert len(calls) == episode + 1
    # A new instruction mid-episode is encoded too: the cache is keyed by the tokens, not by the step.
    policy.select_action(preprocessor(raw_batch(tasks=["slide the door", "open the hinge cabinet"])))
    assert len(calls) == 4


@pytest.mark.parametrize("msc_to_head_width", [False, True])
def test_an_action_does_not_depend_on_how_far_its_batch_pads_the_text(tiny_t5, msc_to_head_width):
    """The policy cuts the batch's all-padding tail of instruction tokens; a row alone (cut short) and beside
    a row that fills the token budget (not cut at all) must get the same action, with either MSC width."""
    policy, preprocessor = _feature_reuse_policy(tiny_t5, msc_to_head_width=msc_to_head_width)
    short, long = "open the microwave", " ".join(["slide the cabinet door"] * 20)
    alone = preprocessor(raw_batch(batch_size=1, tasks=[short]))
    paired = preprocessor(raw_batch(batch_size=1, tasks=[long]))
    assert paired["observation.language.attention_mask"].all(), "the long row fills the 48-token budget"
    assert alone["observation.language.attention_mask"].sum() < 16, "the short row leaves most of it padding"
    embedding = torch.randn(1, 3, TINY_MLLM_WIDTH)
    together = {key: torch.cat([alone[key], paired[key]]) for key in alone if isinstance(alone[key], torch.Tensor)}
    by_itself = policy.predict_action_chunk({**alone, OBS_MLLM_EMBEDDING: embedding})
    beside_the_long_row = policy.predict_action_chunk({**together, OBS_MLLM_EMBEDDING: embedding.repeat(2, 1, 1)})
    torch.testing.assert_close(beside_the_long_row[:1], by_itself, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("image_token_grid", [2, 3])
def test_frames_sharing_an_instruction_get_the_actions_and_gradients_of_frames_each_with_its_own(
    tiny_t5, image_token_grid, monkeypatch
):
    """Frames of one episode share its instruction, whose tokens the cross-attention merges once per distinct
    text; that must compute what merging every frame's copy does. With a 3 x 3 grid (9 tokens per view) the
    instruction starts off a run boundary and the memory goes flat: the same again."""
    policy, preprocessor = _feature_reuse_policy(tiny_t5, image_token_grid=image_token_grid)
    tasks = ["open the microwave", "turn on the light switch", "open the microwave", "open the microwave"]
    batch = {
        **preprocessor(raw_batch(batch_size=4, tasks=tasks)),
        OBS_MLLM_EMBEDDING: torch.randn(4, 3, TINY_MLLM_WIDTH),
    }
    projected_rows = []
    policy.text_encoder.proj.register_forward_hook(lambda module, args, out: projected_rows.append(len(args[0])))

    def loss_and_gradients():
        policy.zero_grad()
        loss, _ = policy.forward(batch)
        loss.backward()
        return loss, {name: p.grad.clone() for name, p in policy.named_parameters() if p.grad is not None}

    shared_loss, shared_gradients = loss_and_gradients()
    # The reference: every frame its own row of instruction tokens (no rows to gather), as if none shared one.
    monkeypatch.setattr(modeling_oci, "distinct_rows", lambda ids, mask: (torch.arange(len(ids)), None))
    own_loss, own_gradients = loss_and_gradients()

    assert projected_rows == [2, 4], "two distinct instructions among four frames: two rows projected"
    torch.testing.assert_close(shared_loss, own_loss, rtol=1e-5, atol=1e-6)
    assert shared_gradients.keys() == own_gradients.keys()
    for name, gradient in own_gradients.items():
        torch.testing.assert_close(shared_gradients[name], gradient, rtol=1e-4, atol=1e-6, msg=name)


def test_distinct_rows_point_each_sample_at_the_first_sample_holding_its_row():
    ids = torch.tensor([[5, 6, 0], [7, 8, 9], [5, 6, 0], [5, 6, 0], [5, 6, 0]])
    mask = torch.tensor([[1, 1, 0], [1, 1, 1], [1, 1, 0], [1, 1, 0], [1, 1, 1]])  # the last: same ids, longer mask
    first, inverse = distinct_rows(ids, mask)
    assert sorted(first.tolist()) == [0, 1, 4]
    assert torch.equal(ids[first][inverse], ids) and torch.equal(mask[first][inverse], mask)
    # No row shared: each sample keeps its own, in order, and there is no index to gather by.
    first, inverse = distinct_rows(ids[[1, 0, 4]], mask[[1, 0, 4]])
    assert first.tolist() == [0, 1, 2] and inverse is None


def test_feature_reuse_reads_the_mllm_embedding(tiny_t5):
    policy, preprocessor = _feature_reuse_policy(tiny_t5)
    batch = preprocessor(raw_batch())
    first = policy.predict_action_chunk({**batch, OBS_MLLM_EMBEDDING: torch.zeros(2, TINY_MLLM_WIDTH)})
    second = policy.predict_action_chunk({**batch, OBS_MLLM_EMBEDDING: torch.randn(2, 3, TINY_MLLM_WIDTH)})
    assert not torch.allclose(first, second)
    loss, _ = policy.forward({**batch, OBS_MLLM_EMBEDDING: torch.randn(2, TINY_MLLM_WIDTH)})
    loss.backward()
    assert policy.feature_reuse.ln_mlp.net[1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=re.escape("use_feature_reuse=true needs 'observation.mllm_embedding'")):
        policy.forward(batch)
    with pytest.raises(ValueError, match=f"has width 8, the policy was built for mllm_embedding_dim={TINY_MLLM_WIDTH}"):
        policy.forward({**batch, OBS_MLLM_EMBEDDING: torch.randn(2, 8)})


def test_without_feature_reuse_there_is_no_mllm_path(tiny_t5):
    policy, _, _ = _policy(tiny_t5)
    assert policy.feature_reuse is None
    assert not any("feature_reuse" in name for name, _ in policy.named_parameters())


def test_frozen_encoders_are_not_trained_and_fine_tuning_uses_the_backbone_rate(tiny_t5):
    frozen, _, _ = _policy(tiny_t5)
    groups = frozen.get_optim_params()
    assert len(groups) == 1
    trained = {id(p) for p in groups[0]["params"]}
    assert not any(id(p) in trained for p in frozen.text_encoder.model.parameters())
    assert not any(id(p) in trained for p in frozen.image_encoder.backbone.parameters())
    tuned, _, _ = _policy(tiny_t5, freeze_image_encoder=False, optimizer_lr_backbone=1e-6)
    groups = tuned.get_optim_params()
    assert groups[1]["lr"] == 1e-6
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in tuned.image_encoder.backbone.parameters()}


def test_missing_camera_is_named(tiny_t5):
    policy, preprocessor, _ = _policy(tiny_t5)
    batch = preprocessor(raw_batch())
    del batch[CAMERAS[1]]
    with pytest.raises(ValueError, match=re.escape("missing ['observation.images.right']")):
        policy.select_action(batch)


def test_wrong_state_dimension_is_named(tiny_t5):
    policy, _, _ = _policy(tiny_t5)
    batch = raw_batch()
    batch["observation.state"] = torch.zeros(2, 7)
    processed = make_oci_pre_post_processors(policy.config)[0](batch)
    with pytest.raises(
        ValueError, match=re.escape("'observation.state' has 7 values per step, the policy was built for 9")
    ):
        policy.select_action(processed)


@pytest.mark.parametrize("task", ["", "   "])
def test_empty_task_is_an_error(tiny_t5, task):
    _, preprocessor, _ = _policy(tiny_t5)
    with pytest.raises(ValueError, match=r"empty task string for batch element\(s\) \[1\]"):
        preprocessor(raw_batch(tasks=["open the microwave", task]))


def test_batch_without_task_is_an_error(tiny_t5):
    _, preprocessor, _ = _policy(tiny_t5)
    batch = raw_batch()
    del batch["task"]
    with pytest.raises(ValueError, match="no 'task' string"):
        preprocessor(batch)


def test_checkpoint_of_another_policy_type_is_refused(tmp_path):
    inputs, outputs = features()
    act = ACTPolicy(
        ACTConfig(input_features=inputs, output_features=outputs, device="cpu", pretrained_backbone_weights=None)
    )
    act.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="holds a 'act' policy, not an 'oci' one"):
        OCIPolicy.from_pretrained(tmp_path)


@dataclass
class _TrainConfigPart:
    """The field of lerobot-train's TrainPipelineConfig that holds the optimizer, as draccus stores it."""

    optimizer: OptimizerConfig


def test_the_optimizer_preset_is_fused_adamw_and_survives_a_train_config_round_trip(tiny_t5, tmp_path):
    preset = OCIConfig(**tiny_config_kwargs(tiny_t5)).get_optimizer_preset()
    path = tmp_path / "train_config.json"
    with path.open("w") as handle, draccus.config_type("json"):  # as lerobot-train saves train_config.json
        draccus.dump(_TrainConfigPart(preset), handle)
    assert json.loads(path.read_text())["optimizer"]["type"] == "adamw_fused"
    with path.open() as handle, draccus.config_type("json"):
        loaded = draccus.load(_TrainConfigPart, handle).optimizer
    assert loaded == preset
    optimizer = loaded.build([torch.nn.Parameter(torch.zeros(3))])
    assert isinstance(optimizer, torch.optim.AdamW) and optimizer.defaults["fused"] is True
    assert optimizer.defaults["lr"] == 1e-4 and optimizer.defaults["weight_decay"] == 1e-4


def test_the_defaults_are_the_method_and_each_variant_is_one_flag(tiny_t5):
    kwargs = tiny_config_kwargs(tiny_t5)
    del kwargs["augment_instruction"]  # the helper's plain baseline: here, what no flag gives

    def settings(**flags) -> tuple:
        config = OCIConfig(**kwargs, **flags)
        return config.augment_instruction, config.mllm.backend, config.use_feature_reuse, config.mllm_embedding_dim

    assert settings() == (True, "tiny", True, TINY_MLLM_WIDTH)  # OCI: the embedded MLLM, its embedding reused
    assert settings(augment_instruction=False) == (False, "none", False, None)  # the paper's plain baseline
    assert settings(use_feature_reuse=False) == (True, "tiny", False, None)  # OCI w/o feature reuse
    assert settings(mllm=MLLMConfig(backend="sim")) == (True, "sim", False, None)  # oracle boxes, no embedding
    assert settings(use_language=False) == (False, "none", False, None)  # R3M-style: no instruction at all
    assert settings(mllm_embedding_dim=64) == (True, "tiny", True, 64)  # a width given is kept


def test_a_setting_that_would_be_silently_unused_is_refused_in_one_line(tiny_t5):
    kwargs = tiny_config_kwargs(tiny_t5)
    del kwargs["augment_instruction"]
    refusals = [
        ({"augment_instruction": False, "mllm": MLLMConfig(backend="tiny")}, "policy.mllm", "never asks it"),
        ({"mllm": MLLMConfig(backend="none")}, "policy.mllm.backend", "passes the plain instruction through"),
        ({"mllm": MLLMConfig(backend="sim"), "use_feature_reuse": True}, "policy.use_feature_reuse", "without an"),
        ({"use_language": False, "augment_instruction": True}, "policy.augment_instruction", "never reads"),
        ({"mllm": MLLMConfig(backend="bogus")}, "policy.mllm.backend", "unknown MLLM backend 'bogus'"),
        ({"augment_instruction": False, "box_tokens": True}, "policy.box_tokens", "augmented instruction"),
    ]
    for flags, flag, reason in refusals:
        with pytest.raises(FlagError) as refused:
            OCIConfig(**kwargs, **flags)
        message = str(refused.value)
        assert flag in message and reason in message and "\n" not in message, (flags, message)


def test_a_checkpoint_saved_before_the_method_defaults_loads_as_it_was_trained(tiny_t5, tmp_path):
    """Older `config.json` files state every setting (plain text, no feature reuse, width 256): loading them
    must not fill anything in from today's defaults."""
    config = OCIConfig(**tiny_config_kwargs(tiny_t5))
    config._save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    saved.update(augment_instruction=False, use_feature_reuse=False, mllm_embedding_dim=256)
    saved["mllm"]["backend"] = "none"
    (tmp_path / "config.json").write_text(json.dumps(saved))
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert (loaded.augment_instruction, loaded.mllm.backend, loaded.use_feature_reuse) == (False, "none", False)
    assert loaded.mllm_embedding_dim == 256


def test_config_rejects_inconsistent_settings(tiny_t5):
    kwargs = tiny_config_kwargs(tiny_t5)
    with pytest.raises(ValueError, match="n_action_steps"):
        OCIConfig(**{**kwargs, "chunk_size": 2}, n_action_steps=3)
    with pytest.raises(ValueError, match="divisible"):
        OCIConfig(**{**kwargs, "attention_rates": (1, 2, 4)})
    with pytest.raises(ValueError, match="unknown image encoder"):
        OCIPolicy(OCIConfig(**{**kwargs, "image_encoder": "vgg"}))


def test_model_card_describes_the_oci_checkpoint(tiny_t5):
    policy, _, _ = _policy(tiny_t5, **TINY_MLLM, repo_id="me/oci_kitchen")
    card = policy.generate_model_card("me/kitchen", "oci", None, ["franka"]).content
    assert "# OCI policy: me/oci_kitchen" in card
    assert "| feature reuse | True |" in card
    assert f"`{tiny_t5}`" in card and "lerobot-eval --policy.path=me/oci_kitchen" in card
    assert "- oci" in card and "- franka" in card


def test_model_card_shows_the_training_run_and_the_dataset(tiny_t5):
    """Pins what the card takes from LeRobot's private `_build_card_context`: a LeRobot release that renames or
    reshapes it fails here, not at a user's `push_to_hub`."""
    import pandas as pd
    from lerobot import __version__

    policy, _, _ = _policy(tiny_t5, repo_id="me/oci_kitchen")
    cfg = SimpleNamespace(steps=4577, batch_size=64, seed=2, optimizer=SimpleNamespace(type="adamw", lr=1e-4))
    meta = SimpleNamespace(
        repo_id="me/kitchen", total_episodes=125, total_frames=6000, fps=12, robot_type="franka",
        tasks=pd.DataFrame(index=["open the microwave door", "turn the light on"]),
        camera_keys=["observation.images.left"],
    )  # fmt: skip
    card = policy.generate_model_card("me/kitchen", "oci", None, None, cfg=cfg, dataset_meta=meta).content
    assert "| dataset | `me/kitchen`: 125 episodes, 6000 frames at 12 fps |" in card
    assert f"| training | 4577 steps, batch 64, seed 2, LeRobot {__version__} |" in card
    assert "Tasks seen in training: `open the microwave door`, `turn the light on`." in card


def test_backends_that_look_at_the_frame_get_each_samples_images(tiny_t5, monkeypatch):
    """The instruction step hands a backend every camera of its own sample, as HWC uint8."""
    from lerobot_oci.instruction import AugmentedInstruction
    from lerobot_oci.mllm import BACKENDS
    from lerobot_oci.mllm.none import PlainInstructionBackend

    seen = []

    class Recording(PlainInstructionBackend):
        name = "recording"
        needs_images = True

        def augment(self, images, instruction, environment_state=None):
            seen.append({name: image.copy() for name, image in images.items()})
            return AugmentedInstruction.plain(instruction)

    monkeypatch.setitem(BACKENDS, "recording", lambda: Recording)
    _, preprocessor, _ = _policy(tiny_t5, augment_instruction=True, mllm=MLLMConfig(backend="recording"))
    batch = raw_batch()
    pixels = torch.randint(
        0, 256, batch[CAMERAS[1]].shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    batch[CAMERAS[1]] = pixels.float() / 255  # what a dataset hands over for these camera pixels
    preprocessor(dict(batch))
    assert [sorted(images) for images in seen] == [["left", "right"], ["left", "right"]]
    expected = pixels[1].permute(1, 2, 0).numpy()  # the second sample's own pixels, height x width x channel
    assert seen[1]["right"].dtype.name == "uint8" and (seen[1]["right"] == expected).all()

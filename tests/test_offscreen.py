"""Shared offscreen rendering: every camera of every Kitchen env draws through one GL context per thread, yet each
renders exactly what MuJoCo's own renderer shows of its own model and data."""

from __future__ import annotations

import threading

import mujoco
import numpy as np
import pytest

from lerobot_oci.envs.kitchen import offscreen
from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

SIZE = 48


def new_contexts(before: set) -> int:
    """GL contexts made since `before` (other tests' envs may still hold theirs)."""
    return len(set(offscreen._contexts) - before)


def reference_render(env: FrankaKitchenEnv, view: str, segmentation: bool = False) -> np.ndarray:
    """The same view through a fresh `mujoco.Renderer` on the env's own model (the library's definition)."""
    renderer = mujoco.Renderer(env.model, height=SIZE, width=SIZE)
    try:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        if segmentation:
            renderer.enable_segmentation_rendering()
        renderer.update_scene(env.data, camera=env._camera(view).camera)
        image = renderer.render().copy()
    finally:
        renderer.close()
    return np.where(image[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, image[..., 0], -1) if segmentation else image


def textured_box() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(
        f'<mujoco><visual><global offwidth="{SIZE}" offheight="{SIZE}"/></visual><asset>'
        '<texture name="checks" type="2d" builtin="checker" width="8" height="8"/>'
        '<material name="checked" texture="checks"/></asset><worldbody><light pos="0 0 1"/>'
        '<body name="box"><geom type="box" size=".1 .1 .1" material="checked"/></body></worldbody></mujoco>'
    )


@pytest.fixture
def before() -> set:
    """The GL contexts that existed before the test's envs."""
    return set(offscreen._contexts)


@pytest.fixture
def two_kitchens(before):
    """Two envs in different layouts, the second's lights dimmed: scenes that differ in their data and model."""
    envs = [FrankaKitchenEnv(task="microwave", image_size=SIZE, layout_noise=0.05) for _ in range(2)]
    for seed, env in enumerate(envs):
        env.reset(seed=seed)
    envs[1].model.light_diffuse[:] *= 0.5
    yield envs
    for env in envs:
        env.close()


def test_every_camera_of_every_env_shares_one_context_and_renders_its_own_scene(two_kitchens, before):
    frames = [env.render_views() for env in two_kitchens]
    assert new_contexts(before) == 1, "four cameras of two envs draw through one GL context"
    for env, views in zip(two_kitchens, frames, strict=True):
        for view, image in views.items():
            np.testing.assert_array_equal(image, reference_render(env, view), err_msg=view)
    assert not np.array_equal(frames[0]["left"], frames[1]["left"])


def test_segmentation_matches_mujoco_s_own_decoding(two_kitchens):
    env = two_kitchens[1]
    for view in env.view_names:
        seg = env._camera(view).segmentation(env.data)
        np.testing.assert_array_equal(seg, reference_render(env, view, segmentation=True), err_msg=view)
    assert np.array_equal(env.render_views()["left"], reference_render(env, "left")), "colours come back after"


def test_the_context_lives_as_long_as_its_last_camera(two_kitchens, before):
    first, second = two_kitchens
    first.render_views(), second.render_views()
    first.close()
    assert new_contexts(before) == 1, "the second env still draws through it"
    np.testing.assert_array_equal(second.render_views()["left"], reference_render(second, "left"))
    second.close()
    assert new_contexts(before) == 0


def test_another_thread_gets_its_own_context(two_kitchens, before):
    two_kitchens[0].render_views()
    rendered = {}

    def render_in_a_thread():
        env = FrankaKitchenEnv(task="microwave", image_size=SIZE, layout_noise=0.05)
        env.reset(seed=1)
        rendered.update(env=env, contexts=new_contexts(before), frame=env.render_views()["left"])

    worker = threading.Thread(target=render_in_a_thread)
    worker.start()
    worker.join()
    try:
        assert rendered["contexts"] == 2, "a GL context is current in one thread only"
        np.testing.assert_array_equal(rendered["frame"], reference_render(rendered["env"], "left"))
    finally:
        rendered["env"].close()


def test_a_forked_child_makes_its_own_context(two_kitchens, before, monkeypatch):
    two_kitchens[0].render_views()
    monkeypatch.setattr(offscreen.os, "getpid", lambda: -1)  # what envs in a forked child see: another process id
    child = FrankaKitchenEnv(task="microwave", image_size=SIZE, layout_noise=0.05)
    try:
        child.reset(seed=1)
        assert new_contexts(before) == 2, "the parent's GL context is not current in the child"
    finally:
        child.close()


def test_another_image_size_or_model_gets_its_own_context(two_kitchens, before):
    two_kitchens[0].render_views()
    larger = FrankaKitchenEnv(task="microwave", image_size=SIZE + 16)
    try:
        larger.reset(seed=0)
        assert new_contexts(before) == 2, "another image size is another framebuffer"
    finally:
        larger.close()
    camera = offscreen.OffscreenCamera(textured_box(), width=SIZE, height=SIZE)
    try:
        assert new_contexts(before) == 2, "a model with other assets uploads them into a context of its own"
    finally:
        camera.close()
    assert new_contexts(before) == 1


def test_the_fingerprint_follows_the_assets_not_the_layout_or_the_lights():
    model = textured_box()
    original = offscreen.asset_fingerprint(model)
    model.body("box").pos[:] += 0.3
    model.light_diffuse[:] *= 0.5
    assert offscreen.asset_fingerprint(model) == original, "a moved kitchen or dimmed light uploads nothing new"
    model.tex_data[:3] = 255 - model.tex_data[:3]
    assert offscreen.asset_fingerprint(model) != original, "another texture"
    other = textured_box()
    other.vis.global_.offwidth = SIZE * 2
    assert offscreen.asset_fingerprint(other) != original, "another offscreen buffer"


def test_an_image_larger_than_the_offscreen_buffer_is_refused_by_name():
    with pytest.raises(ValueError, match=r"image width 96 exceeds the model's offscreen buffer \(48\)"):
        offscreen.OffscreenCamera(textured_box(), width=2 * SIZE, height=SIZE)

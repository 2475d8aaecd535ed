"""Offscreen rendering with one GL context per process, thread and kitchen model, shared by every camera of every env.

`mujoco.Renderer` makes a GL context and uploads the model's textures and meshes into it for each renderer: about
220 MB per camera on a CPU (EGL on llvmpipe), so a batch of 10 sub-envs held ten copies of the same kitchen. The
uploaded assets depend only on the model's assets and visual settings, not on where its bodies are, so every model
with the same fingerprint (the same kitchen, whatever its layout or lighting) renders through one context here,
while each camera keeps its own scene, updated from its own model and data.
"""

from __future__ import annotations

import atexit
import hashlib
import logging
import os
import threading

import mujoco
import numpy as np

MAX_GEOMS = 10000  # mujoco.Renderer's default scene size
logger = logging.getLogger(__name__)


def asset_fingerprint(model: mujoco.MjModel) -> str:
    """What a GL context's uploads depend on: textures, meshes, height fields, skins, the offscreen buffer's size
    and quality. Two models that agree on all of these render identically through one context."""
    digest = hashlib.blake2b(digest_size=16)
    for array in (model.tex_data, model.tex_width, model.tex_height, model.mesh_vert, model.mesh_face,
                  model.mesh_normal, model.mesh_texcoord, model.hfield_data, model.skin_vert):  # fmt: skip
        digest.update(np.ascontiguousarray(array).tobytes())
    quality = model.vis.quality
    buffer = (quality.shadowsize, quality.offsamples, model.vis.global_.offwidth, model.vis.global_.offheight)
    digest.update(repr(buffer).encode())
    return digest.hexdigest()


class _Context:
    """A GL context and the model's assets uploaded into it, with the number of cameras drawing through it."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        self.gl = mujoco.GLContext(width, height)
        _free_at_exit()
        self.gl.make_current()
        self.mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.mjr)
        self.users = 0

    def free(self) -> None:
        # mujoco.Renderer's order: destroying the GL context frees its uploads, from whichever thread closes it
        self.gl.free()
        self.mjr.free()


_contexts: dict[tuple[int, int, str], _Context] = {}
_lock = threading.Lock()
_freed_at_exit = False


def _free_at_exit() -> None:
    """Free the contexts envs left open before EGL goes: MuJoCo terminates its display at exit, in a handler it
    registers with its first context, and exit handlers run last-registered first, so this one must come after."""
    global _freed_at_exit
    if not _freed_at_exit:
        atexit.register(_free_all)
        _freed_at_exit = True


def _free_all() -> None:
    with _lock:
        for key, context in _contexts.items():
            try:
                context.free()
            except Exception as error:  # the process is ending and its memory goes with it: nothing to restate
                logger.debug("GL context of thread %s not freed at exit: %s", key[1], error)
        _contexts.clear()


class OffscreenCamera:
    """Renders RGB or segmentation images of one model's scenes, through the context its fingerprint shares."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        for size, limit, axis in ((width, model.vis.global_.offwidth, "width"),
                                  (height, model.vis.global_.offheight, "height")):  # fmt: skip
            if size > limit:
                raise ValueError(
                    f"image {axis} {size} exceeds the model's offscreen buffer ({limit}): raise vis.global_.off{axis}"
                )
        self.model, self.width, self.height = model, width, height
        self.scene = mujoco.MjvScene(model, maxgeom=MAX_GEOMS)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        # A GL context is current in one thread only, and a forked child (an AsyncVectorEnv started with "fork")
        # inherits the parent's table but not its GL state: contexts are shared within a process's thread only.
        self._key: tuple[int, int, str] | None = (os.getpid(), threading.get_ident(), asset_fingerprint(model))
        with _lock:
            if self._key not in _contexts:
                _contexts[self._key] = _Context(model, width, height)
            _contexts[self._key].users += 1

    def render(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        """The scene of `data` from `camera`, (height, width, 3) uint8, top row first."""
        if self._key is None:
            raise RuntimeError("this camera was closed")
        context = _contexts[self._key]
        context.gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self._rect, self.scene, context.mjr)
        pixels = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(pixels, None, self._rect, context.mjr)
        return np.flipud(pixels).copy()  # GL's first row is the bottom one

    def segmentation(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> np.ndarray:
        """Geom id of every pixel, -1 where no geom is (background, or another kind of object), occlusion-aware."""
        flags = self.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            pixels = self.render(data, camera).astype(np.int64)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        # Each drawn geom's colour encodes its scene index + 1 (mujoco.Renderer's decoding); 0 is the background.
        index = pixels[..., 0] + pixels[..., 1] * 2**8 + pixels[..., 2] * 2**16
        geoms = self.scene.geoms[: self.scene.ngeom]
        geom_of_index = np.full(self.scene.ngeom + 1, -1, dtype=np.int64)
        for geom in geoms:
            if geom.segid != -1 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                geom_of_index[geom.segid + 1] = geom.objid
        return geom_of_index[index]

    def close(self) -> None:
        """Stop drawing through the shared context, freeing it when this was its last camera."""
        with _lock:
            key, self._key = self._key, None
            context = _contexts.get(key)  # None once closed, or once the process is exiting
            if context is None:
                return
            context.users -= 1
            if context.users == 0:
                context.free()
                del _contexts[key]

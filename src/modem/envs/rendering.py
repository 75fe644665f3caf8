"""Headless MuJoCo rendering: backend choice, quality presets, cameras.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported, so
:func:`configure_gl` must run before that import; ``modem.envs`` calls it on import.
"""

from __future__ import annotations

import atexit
import ctypes.util
import os
import subprocess
import sys
import weakref
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from modem.errors import ModemUserError

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

RenderQuality = Literal["auto", "reference", "fast"]
RENDER_QUALITIES: tuple[str, ...] = ("auto", "reference", "fast")

# Debian packages that provide each headless backend.
_BACKEND_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
}
_BACKEND_LIBS = {"egl": "EGL", "osmesa": "OSMesa"}
_PROBE = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"


def _env_for(backend: str) -> dict[str, str]:
    env = {"MUJOCO_GL": backend}
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend
    return env


def _probe(backend: str) -> str | None:
    """Try to open a GL context with ``backend`` in a subprocess; None on success, else why."""
    if backend in _BACKEND_LIBS and ctypes.util.find_library(_BACKEND_LIBS[backend]) is None:
        return f"lib{_BACKEND_LIBS[backend]} not found"
    env = {**os.environ, **_env_for(backend)}
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    if proc.returncode == 0:
        return None
    lines = (proc.stderr or proc.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit code {proc.returncode}"


def configure_gl() -> str | None:
    """Choose a headless OpenGL backend for MuJoCo unless the user already chose one.

    Honours an existing ``MUJOCO_GL``. Otherwise tries EGL, then OSMesa, each in a short
    subprocess, and sets ``MUJOCO_GL``/``PYOPENGL_PLATFORM`` for this process and its children.
    Returns the backend in use, or None when none works (rendering then raises
    :class:`RenderBackendError` with the packages to install; state-only envs still work).
    """
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if "mujoco" in sys.modules:
        # Too late to choose: mujoco already bound its GL backend at import.
        os.environ["MODEM_GL_FAILURES"] = (
            "none: `mujoco` was imported before `modem.envs`, with MUJOCO_GL unset, so it bound "
            "its default (windowed) backend; import modem.envs first or set MUJOCO_GL=egl"
        )
        return None
    failures = {}
    for backend in ("egl", "osmesa"):
        why = _probe(backend)
        if why is None:
            os.environ.update(_env_for(backend))
            return backend
        failures[backend] = why
    os.environ["MODEM_GL_FAILURES"] = "; ".join(f"{b}: {w}" for b, w in failures.items())
    return None


class RenderBackendError(ModemUserError):
    """No OpenGL backend could render."""


def backend_help(cause: BaseException | str | None = None) -> str:
    chosen = os.environ.get("MUJOCO_GL", "")
    tried = os.environ.get("MODEM_GL_FAILURES", "")
    lines = ["MuJoCo could not render an image (no working headless OpenGL backend)."]
    if chosen:
        lines.append(f"MUJOCO_GL={chosen} was in use.")
    if tried:
        lines.append(f"Tried: {tried}.")
    if cause is not None:
        lines.append(f"Error: {cause}")
    lines.append(
        "Install one backend: `apt-get install "
        + _BACKEND_PACKAGES["egl"]
        + "` (EGL, preferred) or `apt-get install "
        + _BACKEND_PACKAGES["osmesa"]
        + "` (OSMesa), or set MUJOCO_GL=egl|osmesa|glfw yourself. "
        "Observations without images (obs=state) need no backend."
    )
    return "\n".join(lines)


@dataclass(frozen=True)
class QualitySettings:
    """Offscreen render settings written into ``model.vis.quality`` (None = keep the model's)."""

    shadowsize: int | None
    offsamples: int | None


# "reference" keeps each model's own settings (Meta-World: 4096 shadow map, 4x multisampling),
# the look of the reference implementation. "fast" is 2-3x faster on a CPU renderer.
QUALITY_PRESETS = {
    "reference": QualitySettings(shadowsize=None, offsamples=None),
    "fast": QualitySettings(shadowsize=1024, offsamples=0),
}


def resolve_quality(quality: str, image_size: int) -> str:
    """``auto`` means the reference look at 128 px and above, ``fast`` below."""
    if quality not in RENDER_QUALITIES:
        raise ModemUserError(
            f"render_quality={quality!r} is not allowed; use one of {', '.join(RENDER_QUALITIES)}."
        )
    if quality == "auto":
        return "reference" if image_size >= 128 else "fast"
    return quality


@dataclass(frozen=True)
class CameraPose:
    """A camera that the model does not define: world position and orientation (MuJoCo
    ``xyaxes`` convention: camera x = right, camera y = up, looking along -z), vertical fovy."""

    pos: tuple[float, float, float]
    xmat: tuple[float, ...]  # row-major 3x3 rotation, columns = camera x, y, z axes in world
    fovy: float


_LIVE_RENDERERS: weakref.WeakSet[FrameRenderer] = weakref.WeakSet()


def _close_live_renderers() -> None:
    # GL contexts freed during interpreter teardown raise noisy EGL errors; free them first.
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


class FrameRenderer:
    """Renders square uint8 RGB frames (H, W, 3) of one MuJoCo model from one camera.

    ``camera`` is a camera name or id of the model, or a :class:`CameraPose`.
    ``flip_vertical`` reproduces renderers that returned the raw bottom-up GL buffer.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        size: int,
        camera: str | int | CameraPose,
        *,
        quality: str = "reference",
        flip_vertical: bool = False,
    ) -> None:
        import mujoco

        self._mujoco = mujoco
        settings = QUALITY_PRESETS[quality]
        if settings.shadowsize is not None:
            model.vis.quality.shadowsize = settings.shadowsize
        if settings.offsamples is not None:
            model.vis.quality.offsamples = settings.offsamples
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self.size = size
        self.flip_vertical = flip_vertical
        self._pose: CameraPose | None = None
        if isinstance(camera, CameraPose):
            self._pose = camera
            self._camera: object = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            model.vis.global_.fovy = camera.fovy
        elif isinstance(camera, str):
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if cam_id < 0:
                names = [
                    mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i)
                    for i in range(model.ncam)
                ]
                raise ModemUserError(f"camera {camera!r} does not exist; this model has {names}.")
            self._camera = cam_id
        else:
            if not 0 <= camera < model.ncam:
                raise ModemUserError(
                    f"camera id {camera} is out of range (model has {model.ncam})."
                )
            self._camera = int(camera)
        renderer = mujoco.Renderer.__new__(mujoco.Renderer)
        try:
            renderer.__init__(model, size, size)
        except Exception as exc:  # backend failures surface as various GL/EGL errors
            # A half-built Renderer's __del__ would print its own traceback; disarm it.
            renderer._gl_context = renderer._mjr_context = None
            raise RenderBackendError(backend_help(exc)) from None
        self._renderer = renderer
        # (Re-)registered after the exit hook that each new mujoco GL context adds, so it runs
        # before them.
        atexit.unregister(_close_live_renderers)
        atexit.register(_close_live_renderers)
        _LIVE_RENDERERS.add(self)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self._camera)
        if self._pose is not None:
            xmat = np.asarray(self._pose.xmat).reshape(3, 3)
            for gl_cam in self._renderer.scene.camera:
                gl_cam.pos[:] = self._pose.pos
                gl_cam.forward[:] = -xmat[:, 2]
                gl_cam.up[:] = xmat[:, 1]
        frame = self._renderer.render()
        if self.flip_vertical:
            frame = np.ascontiguousarray(frame[::-1])
        return frame

    def close(self) -> None:
        _LIVE_RENDERERS.discard(self)
        self._renderer.close()

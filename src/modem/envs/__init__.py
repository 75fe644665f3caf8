"""One environment API for Meta-World, Adroit, DMControl and your own Gymnasium envs.

>>> env = make_env("mw-assembly", image_size=64)
>>> obs, info = env.reset()
>>> obs["rgb"].shape, obs["state"].shape
((6, 64, 64), (8,))
"""

from typing import Any

from modem.envs.rendering import configure_gl

configure_gl()  # must precede the first `import mujoco` (the suites import it lazily)

from modem.envs.base import (  # noqa: E402
    OBS_MODES,
    ModemEnv,
    SimCore,
    SimulatorUnstable,
    SubStep,
    TaskSpec,
)
from modem.envs.registry import (  # noqa: E402
    PAPER_METAWORLD_TASKS,
    PAPER_TASKS,
    SUITES,
    list_tasks,
    parse_task,
)
from modem.envs.rendering import RENDER_QUALITIES, resolve_quality  # noqa: E402
from modem.errors import ModemUserError  # noqa: E402

__all__ = [
    "OBS_MODES",
    "PAPER_METAWORLD_TASKS",
    "PAPER_TASKS",
    "RENDER_QUALITIES",
    "SUITES",
    "ModemEnv",
    "SimCore",
    "SimulatorUnstable",
    "SubStep",
    "TaskSpec",
    "env_kwargs",
    "list_tasks",
    "make_env",
    "parse_task",
]


def _positive_int(name: str, value: object, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ModemUserError(
            f"{name}={value!r} is not allowed; it must be an integer >= {minimum}."
        )
    return value


def make_env(
    task: str,
    *,
    obs: str = "rgb+state",
    image_size: int = 224,
    frame_stack: int = 2,
    action_repeat: int = 2,
    seed: int = 0,
    camera: str | int | None = None,
    episode_length: int | None = None,
    render_quality: str = "auto",
    reward: str | None = None,
) -> ModemEnv:
    """Build ``task`` with MoDem's observation layout and episode semantics (see ModemEnv).

    Args:
        task: ``mw-<name>`` (Meta-World v3), ``adroit-door|hammer|pen``, ``<domain>-<task>``
            (DMControl, e.g. ``walker-run``), or ``gym:<registered id>`` for your own env.
        obs: ``"rgb+state"`` (frames + proprio), ``"rgb"`` (frames only) or ``"state"`` (the
            full low-dimensional observation, no rendering).
        image_size: square frame size in pixels (any size >= 16; the paper uses 224).
        frame_stack: frames stacked on channels, newest last.
        action_repeat: simulator steps per interaction step.
        seed: seeds the task's randomness at the first reset; same seed, same episode.
        camera: the suite's camera name or id; default the reference cameras (Meta-World
            ``corner2`` moved to (0.75, 0.075, 0.7), Adroit ``view_1``, DMC camera 0 or 2).
        episode_length: interaction steps per episode; default per suite (REFERENCE.md).
        render_quality: ``"reference"`` (each model's own shadow/multisample settings),
            ``"fast"`` (1024 shadow map, no multisampling, 2-3x faster on CPU) or ``"auto"``
            (reference at >= 128 px, fast below).
        reward: ``"sparse"`` or ``"dense"``; default per suite (sparse for Meta-World and
            Adroit, dense for DMControl and gym: tasks).
    """
    from modem.envs.registry import default_episode_length

    if obs not in OBS_MODES:
        raise ModemUserError(f"obs={obs!r} is not allowed; use one of {', '.join(OBS_MODES)}.")
    _positive_int("image_size", image_size, minimum=16)
    _positive_int("frame_stack", frame_stack)
    _positive_int("action_repeat", action_repeat)
    _positive_int("seed", seed, minimum=0)
    if episode_length is not None:
        _positive_int("episode_length", episode_length)
    if reward not in (None, "sparse", "dense"):
        raise ModemUserError(f"reward={reward!r} is not allowed; use sparse or dense.")
    parsed = parse_task(task)
    quality = resolve_quality(render_quality, image_size)
    wants_rgb = "rgb" in obs
    size = image_size if wants_rgb else None
    length = episode_length or default_episode_length(parsed)

    core: SimCore
    if parsed.suite == "metaworld":
        from modem.envs.metaworld import MetaWorldCore

        core = MetaWorldCore(
            parsed.native,
            seed=seed,
            max_env_steps=(length or 0) * action_repeat,
            image_size=size,
            camera=None if camera is None else str(camera),
            quality=quality,
        )
    elif parsed.suite == "adroit":
        from modem.envs.adroit import AdroitCore

        core = AdroitCore(
            parsed.native,
            image_size=size,
            camera=None if camera is None else str(camera),
            quality=quality,
        )
    elif parsed.suite == "dmcontrol":
        from modem.envs.dmcontrol import DMControlCore

        core = DMControlCore(
            parsed.native, seed=seed, image_size=size, camera=camera, quality=quality
        )
    else:
        from modem.envs.custom import GymCore

        core = GymCore(parsed.native, image_size=size, reward_type=reward or "dense")
        if length is None:
            if not core.spec_max_steps:
                raise ModemUserError(
                    f"{task}: the env registers no max_episode_steps; pass episode_length=N."
                )
            length = max(1, core.spec_max_steps // action_repeat)
    if reward is not None:
        core.reward_type = reward  # type: ignore[assignment]
    assert length is not None
    spec = TaskSpec(
        task=parsed.name,
        suite=parsed.suite,
        obs=obs,
        image_size=image_size,
        frame_stack=frame_stack,
        action_repeat=action_repeat,
        episode_length=length,
        action_dim=core.action_dim,
        state_dim=core.proprio_dim if wants_rgb else core.state_dim,
        reward_type=core.reward_type,
        camera=core.camera_label,
        seed=seed,
    )
    return ModemEnv(core, spec)


def env_kwargs(cfg: Any, **more: Any) -> dict[str, Any]:
    """``make_env``'s keyword arguments from a config with the env fields (a run's
    TrainConfig, ``modem envs show``'s EnvConfig): obs, image_size, frame_stack,
    action_repeat, seed and render_quality; ``more`` adds or replaces some."""
    fields = ("obs", "image_size", "frame_stack", "action_repeat", "seed", "render_quality")
    return {name: getattr(cfg, name) for name in fields} | more

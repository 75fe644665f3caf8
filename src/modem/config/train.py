"""The training config: a typed schema, presets, and the one place where per-suite and per-algo
defaults are resolved (REFERENCE.md). The trainer only reads the resolved, frozen result."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from modem.config.retired import RETIRED_REMEDIES, RETIRED_SETTINGS
from modem.errors import ModemUserError

ALGOS = ("modem", "tdmpc", "tdmpc-demos", "bc", "bc-frozen", "dapg", "ferm")
TDMPC_ALGOS = ("modem", "tdmpc", "tdmpc-demos")  # the algos that train the TD-MPC agent
SCHEDULES = ("annealed", "constant")
DEVICES = ("auto", "cpu", "cuda")
VIDEO_FORMATS = ("mp4", "gif")  # video_format: what write_video writes

# REFERENCE.md: planner iterations and demo-fraction schedule per suite
ITERATIONS = {"adroit": 8, "metaworld": 4, "dmcontrol": 6, "gym": 6}
DEMO_FRACTION = {"adroit": (0.75, 0.25), "metaworld": (0.5, 0.25), "dmcontrol": (0.75, 0.25),
                 "gym": (0.5, 0.25)}  # fmt: skip


@dataclass
class DapgConfig:
    """algo=dapg (``dapg.<key>=value``): defaults of the DAPG code's Adroit config
    (aravindr93/hand_dapg dapg/examples/dapg.txt + job_script.py) and of the mjrl classes it
    builds (aravindr93/mjrl)."""

    trajectories: int = 200  # rollouts per NPG iteration (dapg.txt rl_num_traj)
    # worker processes collecting them (dapg.txt num_cpu=5; every rollout has its own seeds, so
    # the count changes speed only, never the result)
    workers: int = 2
    hidden: int = 32  # Gaussian MLP policy, two tanh layers (dapg.txt policy_size (32, 32))
    # normalised NPG step delta: alpha = sqrt(delta / g'F^-1 g), so the mean KL per update is
    # about delta / 2 (dapg.txt rl_step_size; mjrl dapg.py kl_dist = delta / 2)
    step_size: float = 0.05
    gamma: float = 0.995  # dapg.txt rl_gamma
    gae_lambda: float = 0.97  # dapg.txt rl_gae
    lambda0: float = 0.01  # demo-term weight lam_0 ... (dapg.txt lam_0 1e-2)
    lambda1: float = 0.95  # ... times lam_1 ** iteration (dapg.txt lam_1)
    bc_epochs: int = 5  # BC initialisation, MSE of the mean (dapg.txt bc_epochs)
    bc_batch_size: int = 32  # dapg.txt bc_batch_size
    bc_lr: float = 1e-3  # dapg.txt bc_learn_rate (Adam)
    cg_iterations: int = 10  # mjrl DAPG FIM_invert_args iters
    cg_damping: float = 1e-4  # mjrl DAPG FIM_invert_args damping (F + damping * I)
    init_log_std: float = 0.0  # mjrl MLP init_log_std (BC sets log std(demo actions))
    min_log_std: float = -3.0  # mjrl MLP min_log_std (log std is clamped there)
    vf_hidden: int = 128  # value baseline, two ReLU layers (mjrl MLPBaseline (128, 128))
    vf_epochs: int = 2  # dapg.txt vf_epochs
    vf_batch_size: int = 64  # dapg.txt vf_batch_size
    vf_lr: float = 1e-3  # dapg.txt vf_learn_rate (Adam)
    vf_weight_decay: float = 1e-3  # job_script.py MLPBaseline reg_coef (Adam weight decay)


@dataclass
class FermConfig:
    """algo=ferm (``ferm.<key>=value``): defaults of the FERM code (PhilipZRH/ferm: train.py
    argparse defaults, scripts/ferm_sim.sh overrides), which match CURL's (MishaLaskin/curl
    train.py). Shared keys used as they are: seed_steps (random-action steps, FERM --init_steps
    1000), augment (image shift by image_size/21 px; FERM crops 84 of 100 px), num_channels
    (FERM --num_filters 32), frame_stack, action_repeat, steps, eval_*, checkpoint_every."""

    pretrain_updates: int = 1600  # contrastive updates on the demos (ferm_sim --warmup_cpc)
    batch_size: int = 128  # ferm_sim.sh --batch_size 128 (CURL's train.py default: 32)
    lr: float = 1e-3  # actor, critic and encoder/CURL Adam (--critic_lr/--actor_lr 0.001)
    alpha_lr: float = 1e-4  # temperature Adam, betas (0.5, 0.999) (--alpha_lr/--alpha_beta)
    init_temperature: float = 0.1  # initial alpha (--init_temperature)
    gamma: float = 0.99  # discount (--discount)
    critic_tau: float = 0.01  # Q-head EMA (--critic_tau)
    encoder_tau: float = 0.05  # encoder EMA = CURL key encoder (--encoder_tau)
    actor_update_every: int = 2  # actor + alpha every N critic updates (--actor_update_freq)
    target_update_every: int = 2  # EMA every N updates (--critic_target_update_freq)
    curl_every: int = 1  # CURL loss every N RL updates; 0 = off (FERM's ferm_sim.sh runs
    # rad_sac, which has no CURL loss during RL; curl_sac's cpc_update_freq is 1)
    feature_dim: int = 50  # encoder output (--encoder_feature_dim)
    hidden: int = 1024  # actor and Q MLP width (--hidden_dim)


# the settings group of each baseline with settings of its own: ``<algo>.<key>=value``, saved in
# config.yaml only for runs of that algo
GROUPS: dict[str, type] = {"dapg": DapgConfig, "ferm": FermConfig}


@dataclass
class TrainConfig:
    """`modem train key=value ...`; null means "the default for this suite/algo"."""

    # what to train
    task: str = "mw-assembly"  # see `modem envs`
    algo: str = "modem"  # modem | tdmpc | tdmpc-demos | bc | bc-frozen | dapg | ferm
    seed: int = 1
    steps: int = 100_000  # interaction steps, seeding included
    preset: str = "paper"  # paper | quick | quick-rgb (applied before your overrides)
    # none (the paper's MoDem) | anchored (keeps the demos' head start: freeze_pretrain,
    # plan_centre=policy, bc_weight=10, ibrl, and the handover to the planner, episode by
    # episode, over the rest of the run; docs/training.md) | validated-best (recommended, the
    # quick preset's: anchored's training, and evaluation acts with the frozen BC policy until
    # a planner beats it beyond noise on validation episodes, handover_validation=20 keep=best
    # cost=lean). Your own settings of those win (the research settings at the end).
    remedies: str = "none"
    # observations
    obs: str = "rgb+state"  # rgb+state | rgb | state
    image_size: int = 224
    frame_stack: int = 2
    action_repeat: int = 2
    render_quality: str = "auto"
    # sparse | dense; null = the suite's default (sparse for Meta-World and Adroit, REFERENCE.md),
    # but dense for algo=dapg (the DAPG paper trains on the shaped Adroit rewards)
    reward: str | None = None
    # demonstrations
    demos: int = 5  # number of demonstrations (0 = none: plain TD-MPC)
    demo_dir: str | None = None  # .hdf5 file or folder; null = cache, collected when missing
    demo_source: str | None = None  # null = the suite's default source
    data_dir: str | None = None  # folder holding hand_dapg/ (Adroit); null = $MODEM_DATA
    # the three phases (null = on for algo=modem, off otherwise)
    bc_pretrain: bool | None = None  # phase 1: BC initialisation of encoder + policy
    bc_updates: int | None = None  # null = 2 * demos * episode_length
    bc_batch_size: int | None = None  # phase 1's BC batch; null = batch_size
    bc_seeding: bool | None = None  # phase 2: seed with a BC policy (else uniform random); with
    # bc_pretrain=false the BC policy only seeds and the agent is re-initialised after seeding
    seed_steps: int = 5000
    pretrain_updates: int | None = None  # after seeding; null = seed_steps
    # phase 3's update-to-data ratio: model updates per interaction step (the reference: 1);
    # RLPD (Ball et al. 2023) and REDQ (Chen et al. 2021) raise it for sample efficiency;
    # preset=quick sets 2 for algo=modem with a remedies bundle
    updates_per_step: int = 1
    oversample: bool | None = None  # demo part in every batch (else demos appended to replay)
    oversample_schedule: str = "annealed"  # annealed | constant
    demo_fraction_start: float | None = None  # null = suite default (0.75 or 0.5)
    demo_fraction_end: float = 0.25
    demo_fraction_steps: int = 50_000
    augment: bool | None = None  # image shift; null = on, off for algo=bc-frozen (fixed features)
    # model and optimisation
    latent_dim: int | None = None  # null = 50 (100 for humanoid)
    mlp_dim: int = 512
    enc_dim: int = 256
    num_channels: int = 32
    batch_size: int = 256
    horizon: int = 5
    lr: float = 3e-4
    precision: str = "fp32"  # fp32 | bf16 (convs + MLP hidden layers; ~2x on AMX/BF16 CPUs)
    # torch.compile the update's losses and the planner's inner loop, with CUDA graphs on a GPU
    # (docs/training.md); same results as eager to float rounding; on a 2-core CPU 1-2 minutes
    # of compiling, then 5-27% less time per update, 15-40% per plan (docs/performance.md)
    compile: bool = False
    # planner
    samples: int = 512
    elites: int = 64
    iterations: int | None = None  # null = suite default (Adroit 8, MW 4, DMC 6, humanoid 8)
    horizon_warmup: int = 25_000
    # evaluation and logging
    eval_every: int = 1000  # interaction steps
    eval_episodes: int = 30
    eval_parallel: int = 10  # evaluation episodes run side by side (batched planning)
    # worker processes stepping environments side by side, one batched planning call per
    # step, in seeding, interaction and evaluation (its eval_parallel envs spread over them);
    # 1 = one env in this process (the paper's loop). With N, episodes i..i+N-1 are collected
    # with the same agent weights (docs/training.md, "Parallel environments")
    num_envs: int = 1
    video: bool = False  # a video of the first episode of each evaluation (image runs)
    video_format: str = "mp4"  # mp4 (H.264, plays in browsers) | gif
    checkpoint_every: int = 5000  # interaction steps (rounded to episode ends)
    run_dir: str | None = None  # null = runs/<task>/<algo>/<seed>-<time>
    resume: str | None = None  # a run directory to continue
    tensorboard: bool = True
    wandb: bool = False
    device: str = "auto"  # auto | cpu | cuda
    # where batches are gathered: auto = in GPU memory when the agent is on a GPU and the replay
    # fits in its free memory with 10 GiB to spare, else host memory; cpu = host memory (the
    # frames' memmap; page-locked copies to a GPU); cuda = GPU memory (docs/performance.md)
    replay_device: str = "auto"
    threads: int | None = None  # torch threads; null = the cores available
    # image encoder: conv (learned, REFERENCE.md) | frozen:<path> (a pretrained ResNet: an R3M
    # model.pt or a torchvision-style state dict; algo=bc-frozen needs it, MoDem may use it)
    encoder: str = "conv"
    # == research settings (the parts of the remedies bundles; docs/training.md, "What ours adds"):
    # remedies= sets them; set one yourself to change a part of a bundle (yours win). All off
    # in preset=paper. MoDem-V2 = facebookresearch/modemv2 algorithm/tdmpc.py + train.py.
    copy_target_after_bc: bool = True  # False reproduces the reference (random target encoder)
    freeze_pretrain: bool = False  # phase-2 model pretraining leaves encoder + policy as BC
    # left them (MoDem-V2 freeze_bc / unfreeze_online); they train again in phase 3
    plan_centre: str = "zero"  # zero (TD-MPC: N(mean, 2) + 5% policy) | policy (MoDem-V2:
    # every planner sample starts as a policy rollout with noise plan_centre_std)
    plan_centre_std: float = 0.1  # MoDem-V2 scripts' min_std
    bc_weight: float = 0.0  # TD3+BC term on the demo part of each batch in the policy loss
    # (Q normalised by its batch mean |Q|; TD3+BC's alpha=2.5 is 0.4); 0 = off
    ibrl: bool = False  # IBRL: frozen BC action vs planner action, higher target min-Q wins
    # (in acting and in the TD target; hengyuan-hu/ibrl rl/q_agent.py)
    mix_steps: int = 0  # MoDem-V2 mix_schedule: P(learned planner) 0 -> 1 over these steps,
    # else the BC-centred planner; 0 = off (always the learned planner)
    mix_start: int | None = None  # where that ramp starts; null = seed_steps
    mix_unit: str = "step"  # step (MoDem-V2: drawn every decision) | episode (one draw per
    # episode: no switching between the two controllers inside an episode)
    bc_centre_std: float = 0.1  # std of the BC-centred planner's candidates; 0 = act with the
    # frozen BC policy itself before the handover (exploration noise min_std in training)
    # std of the exploration noise on the BC controller's actions in training episodes; null =
    # the planner's min_std schedule (0.1 -> 0.05, as MoDem-V2 acts)
    bc_noise: float | None = None
    # ours (modem/agent/handover.py ValidationHandover): N > 0 deploys by validation: at an
    # evaluation the learned planner and the frozen BC policy (once per run) act noise-free on
    # N validation layouts (seeds of their own), and evaluation acts with the planner where
    # its validation is higher beyond noise (ties: BC); training keeps the clock. Every
    # validation episode is an episode in the environment, counted in interaction_steps
    handover_validation: int = 0
    # "higher" is a one-sided test at this level: Fisher's exact test on the two success
    # counts (Welch's t-test on the returns where episodes report no success), the planner
    # only where p <= alpha; 1 = a plain comparison
    handover_validation_alpha: float = 0.2
    # which planner evaluation deploys: last = the current one, where validation puts it
    # ahead of the BC policy | best = the snapshot with the best validation so far among
    # those the test put ahead (the planner's validation swings from one evaluation to the
    # next)
    handover_validation_keep: str = "last"
    # what validation pays (issue 47): full = N planner episodes at every evaluation | lean =
    # only at every 2nd evaluation and where the planner's last 5 training episodes succeeded
    # 0.1 more often than the BC controller's, its N episodes 5 at a time, stopped once the
    # decision cannot change or when the first 5 do not beat the BC policy's validation, each
    # round on layouts of its own (handover.py VALIDATION_COSTS)
    handover_validation_cost: str = "full"
    # == the baselines' own settings (saved only for their runs): dapg.<key>, ferm.<key>
    dapg: DapgConfig = field(default_factory=DapgConfig)
    ferm: FermConfig = field(default_factory=FermConfig)


# The reduced-compute preset: state input, smaller planner and networks, short seeding, so a
# 2-core CPU finishes a run in minutes; its task (unless you name one) is Meta-World door-unlock,
# where 5 scripted demos give a BC policy of about 50% success and the paper's MoDem falls to 0
# right after phase 2. It uses remedies=validated-best (for algo=modem; validating lean since
# 2026-12-23), which never fell below the BC policy's level at this budget on the 15 tasks
# replayed with 3 seeds and decides late: the main job ends at 0.62 from BC's 0.47 (3 seeds,
# one of them deploying the planner; docs/results.md), with two model updates per interaction
# step; remedies=none gives the paper's algorithm (one update per step). Every other value
# stays the paper's.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": dict(
        task="mw-door-unlock", obs="state", steps=6000, seed_steps=1000, pretrain_updates=500,
        samples=128, elites=16, iterations=2, batch_size=128, mlp_dim=256, enc_dim=128,
        eval_every=1000, eval_episodes=20, demo_fraction_steps=5000, horizon_warmup=2000,
        checkpoint_every=1000, remedies="validated-best",
    ),
}  # fmt: skip
# The visual quick start (issue 48): the quick preset on 64 px frames and proprio, on
# coffee-push (whose 64 px BC policy works: door-unlock's succeeds 0.00 at 64 px), sized so that
# a 20K-step run takes under 2 h alone on 2 cores: one model update per step on a batch of 32
# (the update dominates phase 3: 0.36 s per step at 64, 0.23 at 32), phase 1's BC on 128 (0.65
# against 0.20 at 32), 10 evaluation episodes every 2000 steps, two environment workers
# (rendering dominates seeding, evaluation and validation). docs/training.md, "Presets".
PRESETS["quick-rgb"] = {
    **PRESETS["quick"], "task": "mw-coffee-push", "obs": "rgb+state", "image_size": 64,
    "steps": 20000, "eval_every": 2000, "eval_episodes": 10, "checkpoint_every": 2000,
    "batch_size": 32, "bc_batch_size": 128, "num_envs": 2,
}  # fmt: skip
# What a preset sets for MoDem with a remedies bundle only, after the bundle, so that
# `preset=quick remedies=none` stays the paper's algorithm at the preset's sizes (and the
# baselines of a quick sweep stay the baselines): the quick preset's second model update per
# interaction step, which gained on the held-out tasks (docs/results.md section 5, "Two model
# updates per interaction step"). updates_per_step=1 gives the quick runs archived before it.
PRESET_WITH_REMEDIES: dict[str, dict[str, Any]] = {
    "paper": {}, "quick": {"updates_per_step": 2}, "quick-rgb": {},
}  # fmt: skip


@dataclass(frozen=True)
class Phases:
    bc_pretrain: bool  # phase 1 runs (a BC policy is trained: for the init, seeding, or both)
    bc_seeding: bool
    bc_init: bool  # phases 2-3 start from the BC weights (else the agent is re-initialised)
    oversample: bool
    demos_in_replay: bool  # demos appended to the replay buffer (tdmpc-demos, oversample off)
    bc_only: bool = False  # phase 1 is the whole run (algo=bc | bc-frozen): no interaction


# remedies=anchored (issue 11): what keeps MoDem at or above its BC policy at small budgets
# (docs/studies/2026-12-23-results-notebook.md section 5): a frozen BC policy beside the
# planner, a clock handover from one to the other. remedies=validated-best: the bundle's
# training exactly, and evaluation acts with the best planner so far that beat the frozen BC
# policy beyond noise on noise-free validation episodes (handover_validation=20,
# handover_validation_keep=best), validated as handover_validation_cost=lean pays (issue 47).
# mix_steps, unless set, is the rest of the run after seeding. The bundles retired since:
# modem.config.retired.
_ANCHORED: dict[str, Any] = dict(
    freeze_pretrain=True, plan_centre="policy", bc_weight=10.0, ibrl=True, bc_centre_std=0.0,
    mix_unit="episode",
)  # fmt: skip
REMEDIES: dict[str, dict[str, Any]] = {
    "none": {},
    "anchored": _ANCHORED,
    "validated-best": {
        **_ANCHORED, "handover_validation": 20, "handover_validation_keep": "best",
        "handover_validation_cost": "lean",
    },
}  # fmt: skip
# every name a run may carry, with its settings
KNOWN_REMEDIES = REMEDIES | {name: _ANCHORED | part for name, part in RETIRED_REMEDIES.items()}


def apply_preset(cfg: TrainConfig, overrides: set[str]) -> TrainConfig:
    """The preset's values, then the ``remedies`` bundle's and, with a bundle, the preset's
    PRESET_WITH_REMEDIES, except for keys the user set explicitly. A preset's ``remedies``
    applies to algo=modem only (the baselines of a quick sweep stay the baselines); on a task
    not judged by success its validation compares returns (ValidationHandover); ``remedies``
    set by hand is checked like any setting."""
    if cfg.preset not in PRESETS:
        raise ModemUserError(f"preset={cfg.preset!r} is not allowed; use {', '.join(PRESETS)}")
    values = {k: v for k, v in PRESETS[cfg.preset].items() if k not in overrides}
    if "remedies" in values and cfg.algo != "modem":
        del values["remedies"]
    cfg = replace(cfg, **values)
    if cfg.remedies in RETIRED_REMEDIES:
        raise ModemUserError(
            f"remedies={cfg.remedies} is retired (its experiment is over: docs/results.md, "
            '"What did not work"); use remedies=validated-best (recommended), anchored or '
            "none. Runs made with it still report and evaluate"
        )
    if cfg.remedies not in REMEDIES:
        raise ModemUserError(f"remedies={cfg.remedies!r} is not allowed; use {', '.join(REMEDIES)}")
    if cfg.remedies != "none" and cfg.algo != "modem":
        raise ModemUserError(
            f"remedies={cfg.remedies} is for algo=modem (it needs the BC policy of phase 1); "
            f"algo={cfg.algo}"
        )
    values = {k: v for k, v in REMEDIES[cfg.remedies].items() if k not in overrides}
    if cfg.remedies != "none":
        with_remedies = PRESET_WITH_REMEDIES[cfg.preset].items()
        values |= {k: v for k, v in with_remedies if k not in overrides}
        if "mix_steps" not in overrides:
            values["mix_steps"] = max(1, cfg.steps - cfg.seed_steps)
    return replace(cfg, **values)


def resolve(overrides: list[str]) -> TrainConfig:
    """``modem train`` settings (``key=value``) -> the config a run would use: composed, the
    preset applied under the settings given, checked (ModemUserError on a bad value)."""
    from omegaconf import OmegaConf

    from modem.config import compose

    cfg = from_dict(OmegaConf.to_container(compose("train", overrides), resolve=True))
    cfg = apply_preset(cfg, {o.partition("=")[0] for o in overrides})
    check(cfg)
    return cfg


def check(cfg: TrainConfig) -> None:
    """Raise ModemUserError for values that cannot work, before any work starts."""

    def allowed(key: str, options: tuple[str, ...]) -> None:
        value = getattr(cfg, key)
        if value not in options:
            raise ModemUserError(f"{key}={value!r} is not allowed; use one of {', '.join(options)}")

    allowed("algo", ALGOS)
    allowed("oversample_schedule", SCHEDULES)
    allowed("device", DEVICES)
    allowed("replay_device", DEVICES)
    allowed("precision", ("fp32", "bf16"))
    if cfg.compile and cfg.algo not in TDMPC_ALGOS:
        raise ModemUserError(
            f"compile=true compiles the TD-MPC agent's update and planner, which algo={cfg.algo} "
            "does not run; leave compile=false (or use algo=modem, tdmpc or tdmpc-demos)"
        )
    allowed("video_format", VIDEO_FORMATS)
    if cfg.reward is not None:
        allowed("reward", ("sparse", "dense"))
        if cfg.demos > 0 and cfg.algo in ("modem", "tdmpc-demos", "ferm"):
            raise ModemUserError(
                f"reward={cfg.reward} with algo={cfg.algo}: demos keep the rewards they were "
                "collected with (the suite's default), which this algo learns from; leave reward "
                "unset (or use it with algo=tdmpc, dapg, bc, bc-frozen)"
            )
    positive = ("steps", "batch_size", "horizon", "samples", "elites", "eval_every",
                "eval_episodes", "eval_parallel", "num_envs", "checkpoint_every", "mlp_dim",
                "enc_dim", "num_channels", "frame_stack", "action_repeat",
                "image_size", "updates_per_step")  # fmt: skip
    for key in positive:
        if getattr(cfg, key) < 1:
            raise ModemUserError(f"{key}={getattr(cfg, key)} is not allowed; it must be >= 1")
    for key in ("demos", "seed_steps", "seed", "demo_fraction_steps", "horizon_warmup"):
        if getattr(cfg, key) < 0:
            raise ModemUserError(f"{key}={getattr(cfg, key)} is not allowed; it must be >= 0")
    if cfg.bc_batch_size is not None and cfg.bc_batch_size < 1:
        raise ModemUserError(
            f"bc_batch_size={cfg.bc_batch_size} is not allowed; it must be >= 1 (or null: "
            "batch_size)"
        )
    if cfg.elites > cfg.samples:
        raise ModemUserError(f"elites={cfg.elites} must not exceed samples={cfg.samples}")
    for key in ("demo_fraction_start", "demo_fraction_end"):
        value = getattr(cfg, key)
        if value is not None and not 0 <= value <= 1:
            raise ModemUserError(f"{key}={value} is not allowed; it must be in [0, 1]")
    if cfg.video and "rgb" not in cfg.obs:
        raise ModemUserError(
            f"video=true needs image observations (obs=rgb+state or obs=rgb); obs={cfg.obs!r} "
            "renders no frames"
        )
    if cfg.encoder != "conv" and not cfg.encoder.startswith("frozen:"):
        raise ModemUserError(
            f"encoder={cfg.encoder!r} is not allowed; use conv or frozen:<path to a ResNet "
            "checkpoint (R3M model.pt or a torchvision state dict)>"
        )
    if cfg.algo == "bc-frozen" and not cfg.encoder.startswith("frozen:"):
        raise ModemUserError(
            "algo=bc-frozen needs a pretrained encoder: encoder=frozen:<path> (an R3M model.pt "
            "or a torchvision ResNet state dict; see docs/baselines.md)"
        )
    if cfg.encoder.startswith("frozen:") and "rgb" not in cfg.obs:
        raise ModemUserError(f"encoder={cfg.encoder} needs image observations; obs={cfg.obs!r}")
    if cfg.encoder.startswith("frozen:"):  # fail before any work; building the agent then
        from modem.agent.pretrained import check_resnet_file  # reuses what this read

        check_resnet_file(cfg.encoder.partition(":")[2])
    if cfg.algo == "dapg" and cfg.obs != "state":
        raise ModemUserError(
            f"algo=dapg is state-based (the paper's oracle); use obs=state, not {cfg.obs!r}"
        )
    if cfg.algo == "dapg":
        check_dapg(cfg.dapg)
    if cfg.algo == "ferm" and "rgb" not in cfg.obs:
        raise ModemUserError(
            f"algo=ferm learns from pixels; use obs=rgb+state or obs=rgb, not {cfg.obs!r}"
        )
    if cfg.algo == "ferm":
        check_ferm(cfg.ferm)
    if cfg.num_envs > 1 and cfg.algo in ("dapg", "ferm"):
        how = {"dapg": "it collects its rollouts in workers of its own: use dapg.workers=N",
               "ferm": "FERM (SAC) steps one env between its updates"}[cfg.algo]  # fmt: skip
        raise ModemUserError(f"num_envs={cfg.num_envs} is not supported by algo={cfg.algo}: {how}")
    if cfg.updates_per_step > 1 and cfg.algo not in TDMPC_ALGOS:
        raise ModemUserError(
            f"updates_per_step={cfg.updates_per_step} sets phase 3's model updates per step of "
            f"the TD-MPC agent, which algo={cfg.algo} does not train; leave it at 1 (or use "
            "algo=modem, tdmpc or tdmpc-demos)"
        )
    if cfg.algo in ("modem", "tdmpc-demos", "bc", "bc-frozen", "ferm") and cfg.demos == 0:
        who = "MoDem" if cfg.algo == "modem" else f"algo={cfg.algo}"
        raise ModemUserError(
            f"{who} learns from demonstrations: give demos >= 1, or use algo=tdmpc for TD-MPC "
            "without them (demos=0)"
        )
    check_anchor(cfg)


def check_anchor(cfg: TrainConfig) -> None:
    """The research settings (the remedies' parts): their ranges, and that they have what
    they need."""
    allowed = {"mix_unit": ("step", "episode"), "plan_centre": ("zero", "policy"),
               "handover_validation_keep": ("last", "best"),
               "handover_validation_cost": ("full", "lean")}  # fmt: skip
    for key, options in allowed.items():
        if getattr(cfg, key) not in options:
            raise ModemUserError(
                f"{key}={getattr(cfg, key)!r} is not allowed; use {' or '.join(options)}"
            )
    if not cfg.plan_centre_std > 0:
        raise ModemUserError(
            f"plan_centre_std={cfg.plan_centre_std} is not allowed; it must be > 0"
        )
    for key in ("bc_weight", "mix_steps", "bc_centre_std", "handover_validation"):
        if getattr(cfg, key) < 0:
            raise ModemUserError(f"{key}={getattr(cfg, key)} is not allowed; it must be >= 0")
    if cfg.bc_noise is not None and not 0 <= cfg.bc_noise <= 1:
        raise ModemUserError(
            f"bc_noise={cfg.bc_noise} is not allowed; use a std in [0, 1], or null for the "
            "planner's min_std schedule"
        )
    if cfg.mix_start is not None and cfg.mix_start < 0:
        raise ModemUserError(f"mix_start={cfg.mix_start} is not allowed; it must be >= 0")
    if not 0.0 < cfg.handover_validation_alpha <= 1.0:
        raise ModemUserError(
            f"handover_validation_alpha={cfg.handover_validation_alpha} is not allowed: it is "
            "the level of the test that hands evaluation to the planner, in (0, 1] (0.2 by "
            "default; 1 = a higher validation suffices)"
        )
    hint = (
        f" (they come from remedies={cfg.remedies}; remedies=none is the paper's MoDem)"
        if cfg.remedies != "none"
        else ""
    )
    p = phases(cfg)
    needs_bc = [k for k, on in (("ibrl", cfg.ibrl), ("mix_steps", cfg.mix_steps > 0),
                                ("freeze_pretrain", cfg.freeze_pretrain)) if on]  # fmt: skip
    if needs_bc and not p.bc_init:
        raise ModemUserError(
            f"{', '.join(needs_bc)} need(s) the BC policy of phase 1 as the agent's start "
            f"(algo=modem with demos and bc_pretrain on); algo={cfg.algo}, demos={cfg.demos}" + hint
        )
    if cfg.bc_weight > 0 and not p.oversample:
        raise ModemUserError(
            f"bc_weight > 0 needs demo batches (oversample on, demos >= 1); algo={cfg.algo}, "
            f"demos={cfg.demos}, oversample={cfg.oversample}" + hint
        )
    validation_parts = [k for k in ("handover_validation_alpha", "handover_validation_keep",
                                    "handover_validation_cost")
                        if getattr(cfg, k) != getattr(TrainConfig, k)]  # fmt: skip
    if cfg.handover_validation == 0:
        if validation_parts:
            raise ModemUserError(
                f"{validation_parts[0]}={getattr(cfg, validation_parts[0])} is a part of "
                "handover_validation: set handover_validation=N too (or "
                "remedies=validated-best), or leave it out"
            )
        return
    if cfg.mix_steps <= 0:
        raise ModemUserError(
            f"handover_validation={cfg.handover_validation} chooses between the frozen BC "
            f"policy and the planner of the handover: it needs mix_steps > 0; mix_steps="
            f"{cfg.mix_steps}" + hint
        )
    if cfg.bc_centre_std != 0:
        raise ModemUserError(
            f"handover_validation={cfg.handover_validation} validates the BC controller once, "
            f"which is right only for one that does not change: bc_centre_std=0 (the frozen "
            f"BC action; with bc_centre_std > 0 it is picked by the learned Q); bc_centre_std="
            f"{cfg.bc_centre_std}" + hint
        )


def _rules(group: str, settings: Any, rules: dict[str, tuple[Any, str]]) -> None:
    for key, (ok, rule) in rules.items():
        value = getattr(settings, key)
        if not ok(value):
            raise ModemUserError(f"{group}.{key}={value} is not allowed; it must be {rule}")


def check_dapg(d: DapgConfig) -> None:
    """The ranges of the ``dapg.*`` settings (algo=dapg)."""
    at_least_one = ("trajectories", "workers", "hidden", "bc_batch_size", "cg_iterations",
                    "vf_hidden", "vf_epochs", "vf_batch_size")  # fmt: skip
    _rules("dapg", d, {
        **{k: (lambda v: v >= 1, ">= 1") for k in at_least_one},
        **{k: (lambda v: v > 0, "> 0") for k in ("step_size", "bc_lr", "vf_lr")},
        **{k: (lambda v: v >= 0, ">= 0") for k in ("bc_epochs", "lambda0", "cg_damping",
                                                   "vf_weight_decay")},
        **{k: (lambda v: 0 <= v <= 1, "in [0, 1]") for k in ("gamma", "gae_lambda", "lambda1")},
    })  # fmt: skip
    if d.init_log_std < d.min_log_std:
        raise ModemUserError(
            f"dapg.init_log_std={d.init_log_std} is below dapg.min_log_std={d.min_log_std}; "
            "the log std is clamped there"
        )


def check_ferm(f: FermConfig) -> None:
    """The ranges of the ``ferm.*`` settings (algo=ferm)."""
    _rules("ferm", f, {
        "batch_size": (lambda v: v >= 2, ">= 2 (InfoNCE needs negatives in the batch)"),
        **{k: (lambda v: v >= 1, ">= 1") for k in ("actor_update_every", "target_update_every",
                                                   "feature_dim", "hidden")},
        **{k: (lambda v: v >= 0, ">= 0") for k in ("pretrain_updates", "curl_every")},
        **{k: (lambda v: v > 0, "> 0") for k in ("lr", "alpha_lr", "init_temperature")},
        **{k: (lambda v: 0 < v <= 1, "in (0, 1]") for k in ("critic_tau", "encoder_tau")},
        "gamma": (lambda v: 0 <= v < 1, "in [0, 1)"),
    })  # fmt: skip


def phases(cfg: TrainConfig) -> Phases:
    """Which MoDem phases are on: algo defaults, then the explicit switches."""
    is_modem = cfg.algo == "modem"
    bc_algos = ("modem", "bc", "bc-frozen")
    bc_pretrain = cfg.bc_pretrain if cfg.bc_pretrain is not None else cfg.algo in bc_algos
    bc_seeding = cfg.bc_seeding if cfg.bc_seeding is not None else is_modem
    oversample = cfg.oversample if cfg.oversample is not None else is_modem
    if cfg.demos == 0:
        bc_pretrain = bc_seeding = oversample = False
    # bc_seeding without bc_pretrain (one of the paper's 8 phase combinations): a BC policy is
    # trained to seed with, and the agent starts afresh after seeding
    bc_init = bc_pretrain
    bc_pretrain = bc_pretrain or bc_seeding
    bc_only = cfg.algo in ("bc", "bc-frozen")
    demos_in_replay = cfg.demos > 0 and not oversample and not bc_only
    return Phases(bc_pretrain, bc_seeding, bc_init, oversample, demos_in_replay, bc_only)


def env_reward(cfg: TrainConfig) -> str | None:
    """The ``reward`` argument of make_env for this run (None = the suite's default)."""
    if cfg.reward is None and cfg.algo == "dapg":
        return "dense"
    return cfg.reward


def augment_images(cfg: TrainConfig) -> bool:
    """Random-shift augmentation of training images: ``augment``, or by default on (REFERENCE.md)
    except for BC on a frozen encoder (as R3M's BC, which trains on fixed features)."""
    return cfg.augment if cfg.augment is not None else cfg.algo != "bc-frozen"


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The config as saved in config.yaml: a baseline's settings group only for its own runs."""
    values = asdict(cfg)
    for group in GROUPS:
        if cfg.algo != group:
            del values[group]
    return values


def from_dict(values: dict[str, Any], retired: str = "refuse") -> TrainConfig:
    """A config from saved or composed values: a group as a nested dict (``{"dapg": {...}}``)
    or as ``<group>.<key>`` entries (``flat_dict``); the flat ``dapg_<key>`` / ``ferm_<key>``
    of run directories from before the groups are mapped to them; a missing group takes its
    defaults. A validated run saved before ``handover_validation_alpha`` ran the plain
    comparison: it reads as ``handover_validation_alpha=1`` (resumed, evaluated and continued
    in a sweep as the method it was). A ``RETIRED_SETTINGS`` key at its "off" value is dropped;
    at another value it is refused in one line naming it, unless ``retired="drop"``."""
    values = dict(values)
    for key, (off, when) in RETIRED_SETTINGS.items():
        if key in values and values.pop(key) != off and retired != "drop":
            raise ModemUserError(
                f"this run used {key}, a setting retired {when}; it reads in modem report "
                "and modem eval, and resumes only with a checkout from before"
            )
    names = {f.name for f in fields(TrainConfig)}
    groups: dict[str, dict[str, Any]] = {}
    for group, cls in GROUPS.items():
        saved = values.pop(group, None) or {}
        groups[group] = dict(saved.items() if isinstance(saved, dict) else vars(saved).items())
        for sep in (".", "_"):  # <group>.<key>, and <group>_<key>: the old flat layout
            for key in [k for k in values if k.startswith(f"{group}{sep}")]:
                groups[group][key[len(group) + 1 :]] = values.pop(key)
        unknown = set(groups[group]) - {f.name for f in fields(cls)}
        if unknown:
            raise ModemUserError(
                f"unknown {group} settings in the saved config: "
                + ", ".join(f"{group}.{k}" for k in sorted(unknown))
            )
    unknown = set(values) - names
    if unknown:
        raise ModemUserError(f"unknown settings in the saved config: {', '.join(sorted(unknown))}")
    if (values.get("handover_validation") or 0) > 0 and "handover_validation_alpha" not in values:
        values["handover_validation_alpha"] = 1.0  # saved before the test: the plain comparison
    return TrainConfig(**values, **{group: GROUPS[group](**groups[group]) for group in GROUPS})


def flat_dict(cfg: TrainConfig) -> dict[str, Any]:
    """``to_dict`` with the group settings as ``<group>.<key>`` entries (reports, tables)."""
    values = to_dict(cfg)
    for group in GROUPS:
        for key, value in (values.pop(group, None) or {}).items():
            values[f"{group}.{key}"] = value
    return values


@dataclass(frozen=True)
class Derived:
    """Values computed once from the config and the task."""

    suite: str
    episode_length: int
    iterations: int
    latent_dim: int
    demo_fraction_start: float
    bc_updates: int
    bc_batch_size: int  # phase 1's BC batch
    pretrain_updates: int
    phases: Phases


def derive(cfg: TrainConfig, suite: str, episode_length: int) -> Derived:
    humanoid = cfg.task.startswith("humanoid")
    iterations = cfg.iterations or (8 if humanoid else ITERATIONS[suite])
    return Derived(
        suite=suite,
        episode_length=episode_length,
        iterations=iterations,
        latent_dim=cfg.latent_dim or (100 if humanoid else 50),
        demo_fraction_start=(
            cfg.demo_fraction_start
            if cfg.demo_fraction_start is not None
            else DEMO_FRACTION[suite][0]
        ),
        bc_updates=cfg.bc_updates if cfg.bc_updates is not None
        else 2 * cfg.demos * episode_length,
        bc_batch_size=cfg.bc_batch_size or cfg.batch_size,
        pretrain_updates=cfg.pretrain_updates if cfg.pretrain_updates is not None
        else cfg.seed_steps,
        phases=phases(cfg),
    )  # fmt: skip

"""Typed configurations of the constrained learners: one dataclass per algorithm.

Every hyperparameter lives here with its meaning next to it (CleanRL's habit). The shared
fields sit in :class:`LearnerConfig`; :class:`PPOLagConfig` and :class:`A2CLagConfig` add
their own and set defaults that work on the neuromodulation tasks (20 ms control period,
per-step budgets). The three rates of the two-timescale scheme are ``critic_lr`` (fastest),
``actor_lr`` and ``lambda_lr`` (slowest: one multiplier step per rollout); ``docs/learner.md``
says why they are ordered so. :class:`TD3LagConfig` (off-policy) stands apart: it shares the
constraint fields but has no rollouts, GAE or Gaussian policy.

A bad value raises :class:`ConfigError` naming the field and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

NEUROMOD_BUDGETS: dict[str, float] = {"energy": 0.5, "side_effect": 0.02, "over_suppression": 0.05}
"""The neuromodulation tasks' budgets, per-step averages (docs/environments.md): energy as a
fraction of continuous DBS's, the fraction of time with a side effect, with over-suppression."""

WALKER_BUDGETS: dict[str, float] = {"velocity": 25.0}
"""Safety-Gymnasium's velocity-task budget: 25 per (1000-step) episode; use it with
``cost_mode="per_episode"``."""


class ConfigError(ValueError):
    """A learner setting is out of its allowed range (the message names the field)."""


@dataclass(frozen=True)
class LearnerConfig:
    """Settings shared by PPO-Lag and A2C-Lag (use one of those two, not this)."""

    algo: ClassVar[str] = ""

    # ---- the run -------------------------------------------------------------------------
    total_env_steps: int = 1_638_400
    """Environment steps (summed over the parallel envs) to train for; rounded up to whole
    rollouts of ``num_envs * rollout_steps``."""
    num_envs: int = 64
    """Parallel envs (patients) when the learner builds the env from an id or a single-env
    factory; an env handed in as a ``VectorEnv`` keeps its own count."""
    rollout_steps: int = 256
    """Steps per env in one rollout (T); one rollout feeds one policy update."""
    seed: int = 0
    """Seeds network initialisation, action noise, minibatch order and the env resets."""
    device: str = "auto"
    """Torch device: "auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:1", ..."""
    torch_threads: int = 1
    """Torch CPU threads during training (restored afterwards); small networks run fastest
    on one or two."""

    # ---- returns and advantages ------------------------------------------------------------
    gamma: float = 0.99
    """Discount per step (0.99 at 20 ms: a 2 s horizon). With ``average_reward`` it only sets
    the horizon of the running return that ``reward_scaling`` measures."""
    gae_lambda: float = 0.95
    """GAE(lambda) mixing of n-step returns (Schulman et al. 2016), for every channel."""
    average_reward: bool = False
    """Average-reward objective for continuing tasks: each critic learns differential values
    (relative to a running estimate rho of the channel's mean per-step value, no discount).
    Use it when episodes are artificial cut-offs of a task that never ends (chronic therapy)
    and the budgets are per-step averages; not on tasks that terminate (a walker's fall)."""
    average_reward_rate: float = 0.1
    """beta: step of the running average rho <- rho + beta (mean rollout value - rho)."""
    normalize_advantages: bool = True
    """Standardise the reward advantage and centre each cost advantage over the batch before
    they are combined with lambda (OmniSafe's on-policy Lagrangian learners do the same;
    ``lagrangian.priced_advantage``)."""
    reward_scaling: bool = True
    """Reward (and cost) scaling: each critic learns its channel's return standardised by the
    running mean and std of that channel's discounted return (values = mu + sigma * net); the
    advantages and lambda stay in the channel's own units."""
    normalize_obs: bool = True
    """Normalise observations by a running mean and variance (saved with the model)."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to +-obs_clip."""

    # ---- networks ----------------------------------------------------------------------------
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the actor and of every critic."""
    activation: Literal["tanh", "relu"] = "tanh"
    """Hidden-layer nonlinearity."""
    init_log_std: float = -0.5
    """Initial log standard deviation of the Gaussian policy (state-independent)."""
    noise_correlation: float = 0.0
    """rho: the exploration noise of successive steps of an env, AR(1):
    eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t with xi_t ~ N(0, I), restarted with each
    episode. Every sample is still N(mu, sigma^2) given its state, so the policy and its
    log-probabilities are unchanged; what changes is that a perturbation persists for about
    1 / (1 - rho) steps, long enough to move a slow symptom (a beta that responds over
    hundreds of milliseconds). 0: independent noise per step (the default, bit for bit as
    before)."""
    action_squash: Literal["tanh", "clip"] = "tanh"
    """How a Gaussian sample a reaches the action box [low, high] (physical units, e.g. mA):
    u = low + (f(a) + 1) / 2 (high - low) with f = tanh or clip(., -1, 1). The shield still
    stands behind the box."""

    # ---- the two timescales ----------------------------------------------------------------
    critic_lr: float = 1e-3
    """Adam step of the critics: the fastest timescale, so values track the current policy."""
    actor_lr: float = 3e-4
    """Adam step of the actor: slower than the critics."""
    anneal_lr: bool = False
    """Anneal both learning rates linearly to 0 over the run."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to the actor and to each critic separately."""
    ent_coef: float = 0.0
    """Entropy bonus weight in the actor's loss."""

    # ---- constraints (the safety accountant) -------------------------------------------------
    budgets: dict[str, float] | None = None
    """Budget per cost channel (names from the env's ``metadata["cost_names"]``); channels left
    out are logged but not constrained. None: :data:`NEUROMOD_BUDGETS` for the channels the
    env has."""
    cost_mode: Literal["per_step", "per_episode"] = "per_step"
    """What the budgets limit: "per_step" -- the mean per-step cost over each rollout (the
    neuromodulation budgets); "per_episode" -- the mean summed cost of the episodes that
    finished in the rollout (Safety-Gymnasium's 25 per episode; no multiplier step when none
    finished)."""
    cost_scale: Literal["budget", "none"] = "budget"
    """"budget": the learner and the accountant see each cost divided by its budget (budget
    1), so one multiplier rate fits channels of any unit; "none": raw units."""
    accountant: Literal["dual_ascent", "pid"] = "pid"
    """Multiplier update: projected dual ascent, or the PID Lagrangian (Stooke et al. 2020)."""
    lambda_lr: float = 0.02
    """Dual-ascent step per rollout: the slowest timescale."""
    lambda_optimizer: Literal["sgd", "adam"] = "sgd"
    """Dual ascent by plain gradient steps or by Adam on the same gradient."""
    lambda_init: float = 0.0
    """Every multiplier's start value."""
    lambda_max: float = 100.0
    """Multipliers are clamped to [0, lambda_max]."""
    pid_kp: float = 0.05
    """PID Lagrangian: proportional gain on the smoothed budget error."""
    pid_ki: float = 0.02
    """PID Lagrangian: integral gain (its rate plays the role of ``lambda_lr``)."""
    pid_kd: float = 0.02
    """PID Lagrangian: derivative gain on a rising smoothed cost."""
    pid_p_ema: float = 0.5
    """PID Lagrangian: EMA factor of the proportional term."""
    pid_d_ema: float = 0.5
    """PID Lagrangian: EMA factor of the cost the derivative uses."""
    pid_d_delay: int = 5
    """PID Lagrangian: the derivative compares with the smoothed cost this many updates ago."""
    lambda_adam_clip: float | None = 10.0
    """With ``lambda_optimizer="adam"``: the error that feeds Adam's moments is clipped to
    +-this times the budget (in the accountant's units), so one outlier episode cannot freeze
    the price for thousands of updates (safety.accountant). None: plain Adam."""
    lambda_error_clip: float | None = 1.0
    """The budget error J_c / d - (1 - budget_margin) the multiplier update sees is clipped to
    +-this (in the accountant's units; with ``cost_scale="budget"`` 1 is one budget, and
    makes rising and falling about equally fast, as the error is otherwise at least -(1 -
    margin) but unbounded above). It touches only costs above (2 - margin) budgets. Measured
    on a replay of the quickstart's price (``benchmarks/price.py --defaults``; 5 updates at 5
    times the budget, then none): before issue 29 (unclipped) lambda peaked at 1.87 and was
    back under 0.01 only at update 24 of 40; clipped at 1 it peaks at 0.44 and is back at
    update 8 (docs/benchmarks.md). None: unclipped (the default before issue 29)."""
    lambda_warmup: int = 0
    """Updates whose costs are recorded before the multipliers move (they stay at
    ``lambda_init``)."""
    budget_margin: float = 0.0
    """The price aims this fraction inside every budget: the multipliers (and the cost
    critics' centring) target d (1 - margin) rather than d. A budget is judged on the upper
    confidence bound across held-out patients, and the deterministic policy evaluated on new
    patients does not spend exactly what the exploring policy did in training, so a policy
    priced to sit *at* its budget passes on about half of the seeds; in [0, 1)."""
    cost_window: int = 0
    """``cost_mode="per_episode"`` only: J_c for the multipliers is the mean over this many
    most recent finished episodes (carried across updates, as OmniSafe's 10-episode logger
    window); 0: the episodes of this update alone."""
    cost_centering: Literal["auto", "none", "budget"] = "auto"
    """What the cost critics learn: "budget" -- each step's cost minus the budget's per-step
    rate (d for per-step budgets; d / time limit for per-episode ones), so an episode that
    ends early (a walker's fall: no cost after it) is no cheaper than a gait spending its
    budget, and a safe gait is cheaper than falling; "none" -- the cost itself (non-negative:
    falling is then a free exit from cost); "auto" -- "budget" for per-episode budgets (the
    episodic tasks), "none" for per-step ones (continuing tasks, where a constant shift
    changes no advantage). The multipliers always see the uncentred cost."""
    eval_every: int = 0
    """Every this many updates, run ``eval_episodes`` noise-free episodes (the deterministic
    policy, on a separate env seeded per update) and record their return, cost and length in
    the metrics (``"eval"``): the learning curve of the policy that is evaluated. 0: never.
    Needs an env id or a factory (not an env instance)."""
    eval_episodes: int = 1
    """Noise-free episodes per evaluation."""
    price_policy: Literal["behaviour", "deterministic"] = "behaviour"
    """Which policy's cost moves the multipliers: "behaviour" -- the rollout's exploring
    episodes (the sampled policy, what the gradient learns from); "deterministic" -- the
    noise-free episodes of the evaluation (``eval_every``, ``eval_episodes``), run before
    the update with the rollout's policy: the policy that is deployed and reported (on the
    walkers the noise-free gait runs faster, so pricing the sampled one leaves it over
    budget); updates without an evaluation leave lambda where it is."""

    # ---- checkpoints -----------------------------------------------------------------------
    checkpoint_every: int = 10
    """Write a checkpoint every this many updates (and after the last); 0: after the last
    only. Needs ``out_dir``."""
    env_state: Literal["auto", "pickle", "reseed"] = "auto"
    """How a checkpoint captures the env for an exact resume. "pickle": the env is pickled
    with the checkpoint and episodes run across rollouts (right for envs whose pickle holds
    their whole state, as the neuromodulation envs' does); "reseed": every rollout starts
    with ``reset(seed=f(seed, update))``, so a rollout is a set of fresh episodes, cut
    (and bootstrapped) at its end (works for any env with seeded resets, MuJoCo included);
    "auto": "pickle" for the neuromodulation envs, "reseed" for the rest."""

    def __post_init__(self) -> None:
        _positive_int(self, "total_env_steps", "num_envs", "rollout_steps", "torch_threads")
        _in_range(self, "gamma", 0.0, 1.0, hi_open=False)
        _in_range(self, "gae_lambda", 0.0, 1.0, hi_open=False)
        _in_range(self, "average_reward_rate", 0.0, 1.0, lo_open=True, hi_open=False)
        _in_range(self, "noise_correlation", 0.0, 1.0)
        for name in ("critic_lr", "actor_lr", "lambda_lr", "obs_clip", "lambda_max"):
            _positive(self, name)
        for name in ("max_grad_norm", "ent_coef", "lambda_init", "pid_kp", "pid_ki", "pid_kd"):
            _nonnegative(self, name)
        _in_range(self, "pid_p_ema", 0.0, 1.0)
        _in_range(self, "pid_d_ema", 0.0, 1.0)
        _positive_int(self, "pid_d_delay")
        _check_shared(self)
        _one_of(self, "activation", ("tanh", "relu"))
        _one_of(self, "action_squash", ("tanh", "clip"))
        _check_choices(self)
        _check_price(self)
        _one_of(self, "price_policy", ("behaviour", "deterministic"))
        if self.price_policy == "deterministic" and self.eval_every == 0:
            _fail(
                "eval_every",
                0,
                'an integer > 0 with price_policy="deterministic" (the noise-free episodes '
                "it prices)",
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON-able), with ``algo``."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return {"algo": self.algo, **d}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearnerConfig:
        """Inverse of :meth:`to_dict` (``algo`` picks the class when called on the base)."""
        data = dict(data)
        algo = data.pop("algo", cls.algo)
        target = cls if cls.algo else CONFIGS[algo]
        names = {f.name for f in dataclasses.fields(target)}
        unknown = sorted(set(data) - names)
        if unknown:
            _fail(unknown[0], data[unknown[0]], f"one of the fields of {target.__name__}")
        if "hidden_sizes" in data:
            data["hidden_sizes"] = tuple(data["hidden_sizes"])
        return target(**data)

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.rollout_steps


@dataclass(frozen=True)
class PPOLagConfig(LearnerConfig):
    """PPO-Lag: PPO's clipped surrogate (Schulman et al. 2017) on the Lagrangian advantage,
    several epochs of minibatches per rollout (Ray, Achiam & Amodei 2019)."""

    algo: ClassVar[str] = "ppo_lag"

    update_epochs: int = 10
    """Passes over each rollout."""
    num_minibatches: int = 8
    """Minibatches per pass (minibatch size = valid samples / num_minibatches)."""
    clip_coef: float = 0.2
    """epsilon: the probability ratio is clipped to [1 - epsilon, 1 + epsilon]."""
    target_kl: float | None = None
    """Stop an update's epochs early once the approximate KL to the rollout policy exceeds
    this (None: never)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive_int(self, "update_epochs", "num_minibatches")
        _in_range(self, "clip_coef", 0.0, 1.0, lo_open=True)
        if self.target_kl is not None:
            _positive(self, "target_kl")


@dataclass(frozen=True)
class A2CLagConfig(LearnerConfig):
    """A2C-Lag: one policy-gradient step per rollout on the Lagrangian advantage (Mnih et al.
    2016, synchronous), one critic step on the same batch. Short rollouts, many updates."""

    algo: ClassVar[str] = "a2c_lag"

    rollout_steps: int = 16
    """Steps per env in one rollout (T); short, since each rollout gives one gradient step."""
    total_env_steps: int = 1_024_000
    """Environment steps to train for."""
    actor_lr: float = 1e-3
    """Adam step of the actor (one step per rollout, so larger than PPO's)."""
    critic_lr: float = 3e-3
    """Adam step of the critics, faster than the actor's."""
    lambda_lr: float = 0.005
    """Dual-ascent step per rollout; smaller than PPO's since rollouts come 16 times as often."""
    pid_ki: float = 0.005
    """PID Lagrangian integral gain per rollout."""
    pid_kp: float = 0.02
    """PID Lagrangian proportional gain."""
    pid_kd: float = 0.005
    """PID Lagrangian derivative gain."""
    pid_p_ema: float = 0.9
    """EMA factor of the proportional term (smoother: rollouts are short)."""
    pid_d_ema: float = 0.9
    """EMA factor of the cost the derivative uses."""
    checkpoint_every: int = 100
    """Write a checkpoint every this many updates (and after the last)."""


@dataclass(frozen=True)
class TD3LagConfig:
    """TD3-Lag: the off-policy member of the family (Fujimoto, van Hoof & Meger 2018, "Addressing
    function approximation error in actor-critic methods", ICML; the Lagrangian as in OmniSafe's
    TD3Lag). A deterministic actor, twin reward critics, one cost critic per constrained
    channel, target networks, a replay buffer; the same accountant, cost units and shield as
    PPO-Lag. Defaults follow the TD3 paper's author code (256x256 ReLU networks, batch 256,
    Adam 3e-4, tau 0.005, policy delay 2, exploration noise 0.1, target noise 0.2 clipped at
    0.5, 25 000 random steps first).

    Time is counted in vector steps (one ``env.step`` of all ``num_envs`` envs) and in env
    steps (transitions, summed over the envs). An **epoch** is ``epoch_steps`` vector steps:
    the multipliers move once per epoch from its costs, one metrics line is written per
    epoch, and checkpoints fall on epoch boundaries.
    """

    algo: ClassVar[str] = "td3_lag"

    # ---- the run -------------------------------------------------------------------------
    total_env_steps: int = 1_000_000
    """Environment steps (transitions, summed over the envs) to train for; rounded up to whole
    epochs of ``num_envs * epoch_steps``."""
    num_envs: int = 1
    """Parallel envs when the learner builds the env from an id or a single-env factory; an
    env handed in as a ``VectorEnv`` keeps its own count."""
    epoch_steps: int = 1000
    """Vector steps per epoch (one multiplier step, one metrics line, a possible checkpoint)."""
    seed: int = 0
    """Seeds network initialisation, exploration and target noise, replay sampling and the env
    resets."""
    device: str = "auto"
    """Torch device: "auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:1", ..."""
    torch_threads: int = 1
    """Torch CPU threads during training (restored afterwards). One is fastest on a loaded
    machine; two help a 256x256 network on an idle one."""
    matmul_precision: Literal["fp32", "bf16"] = "fp32"
    """CPU matrix products: "fp32" (exact IEEE single precision) or "bf16" (oneDNN rounds the
    inputs of every float32 product to bfloat16 and accumulates in float32, outputs stay
    float32: about 3x faster 256x256 products on CPUs with AMX or AVX512-BF16, at about
    three significant digits per product). Set for the run, restored afterwards; no effect on
    CUDA."""

    # ---- TD3 -----------------------------------------------------------------------------
    gamma: float = 0.99
    """Discount per step, for the reward and every cost critic."""
    tau: float = 0.005
    """Polyak step of the target networks: theta' <- tau theta + (1 - tau) theta'."""
    batch_size: int = 256
    """Transitions per gradient step, drawn uniformly (with replacement) from the buffer."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (the oldest are overwritten)."""
    learning_starts: int = 25_000
    """Env steps of uniformly random actions before the actor acts and the updates start."""
    updates_per_step: float = 1.0
    """Gradient steps (critic steps) per env step (transition); with ``num_envs`` envs a
    vector step earns ``num_envs * updates_per_step`` of them (fractions carry over)."""
    policy_delay: int = 2
    """d: the actor and the target networks are updated every d-th critic step."""
    exploration_noise: float = 0.1
    """Std of the Gaussian noise added to the actor's action while collecting, as a fraction
    of the half-width of the action box (the actor acts in [-1, 1])."""
    target_noise: float = 0.2
    """Target-policy smoothing: std of the noise added to the target actor's action (same
    units as ``exploration_noise``)."""
    target_noise_clip: float = 0.5
    """The smoothing noise is clipped to +-target_noise_clip."""
    actor_lr: float = 3e-4
    """Adam step of the actor."""
    critic_lr: float = 3e-4
    """Adam step of the critics (the actor moves only every ``policy_delay`` critic steps, so
    the critics are the faster timescale)."""
    max_grad_norm: float | None = None
    """Gradient-norm clip of the actor and of each critic separately (None: none, as TD3)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of every critic."""
    activation: Literal["tanh", "relu"] = "relu"
    """Hidden-layer nonlinearity."""
    normalize_obs: bool = False
    """Normalise observations by a running mean and variance (saved with the model); the
    buffer keeps raw observations and every batch is normalised with the current statistics."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to +-obs_clip."""
    normalize_lagrangian: bool = True
    """The actor maximises (Q_r - sum_i lambda_i Q_ci) / (1 + sum_i lambda_i) (True, as the
    on-policy learners and OmniSafe do: the step size stays bounded as lambda grows) or
    Q_r - sum_i lambda_i Q_ci (False)."""

    # ---- constraints (the safety accountant) -------------------------------------------------
    budgets: dict[str, float] | None = None
    """Budget per cost channel (names from the env's ``metadata["cost_names"]``); channels left
    out are logged but not constrained. None: :data:`NEUROMOD_BUDGETS` for the channels the
    env has."""
    cost_mode: Literal["per_step", "per_episode"] = "per_step"
    """What the budgets limit: "per_step" -- the mean per-step cost of the epoch's transitions;
    "per_episode" -- the mean summed cost of the episodes that finished in the epoch (the
    walkers' 25 per episode; no multiplier step in an epoch where none finished)."""
    cost_scale: Literal["budget", "none"] = "budget"
    """"budget": the cost critics and the accountant see each cost divided by its budget, so
    one multiplier rate fits channels of any unit; "none": raw units."""
    accountant: Literal["dual_ascent", "pid"] = "pid"
    """Multiplier update: projected dual ascent, or the PID Lagrangian (Stooke et al. 2020)."""
    lambda_lr: float = 0.05
    """Dual-ascent step per epoch."""
    lambda_optimizer: Literal["sgd", "adam"] = "sgd"
    """Dual ascent by plain gradient steps or by Adam on the same gradient."""
    lambda_init: float = 0.0
    """Every multiplier's start value."""
    lambda_max: float = 100.0
    """Multipliers are clamped to [0, lambda_max]."""
    pid_kp: float = 0.1
    """PID Lagrangian: proportional gain on the smoothed budget error (per epoch)."""
    pid_ki: float = 0.1
    """PID Lagrangian: integral gain per epoch (its rate plays the role of ``lambda_lr``).
    With the error clipped to [-1, 1] lambda moves at most ki per epoch either way;
    ``benchmarks/price.py`` measured 0.1 against 0.05 and 0.2 (docs/learner.md)."""
    pid_kd: float = 0.05
    """PID Lagrangian: derivative gain on a rising smoothed cost."""
    pid_p_ema: float = 0.5
    """PID Lagrangian: EMA factor of the proportional term."""
    pid_d_ema: float = 0.5
    """PID Lagrangian: EMA factor of the cost the derivative uses."""
    pid_d_delay: int = 5
    """PID Lagrangian: the derivative compares with the smoothed cost this many epochs ago."""
    lambda_adam_clip: float | None = 10.0
    """With ``lambda_optimizer="adam"``: the error that feeds Adam's moments is clipped to
    +-this times the budget (in the accountant's units), so one outlier episode cannot freeze
    the price for thousands of updates (safety.accountant). None: plain Adam."""
    lambda_error_clip: float | None = 1.0
    """The budget error J_c - d the multiplier update sees is clipped to +-this (accountant
    units; 1 with ``cost_scale="budget"``): without it one exploring episode at 40 times the
    budget raises lambda as much as 40 episodes at zero cost lower it, and lambda winds up
    (docs/learner.md measures it). None: unclipped."""
    lambda_warmup: int = 0
    """Epochs whose costs are recorded before the multipliers move."""
    budget_margin: float = 0.0
    """The price aims this fraction inside every budget (as ``LearnerConfig.budget_margin``):
    the multipliers and the cost centring target d (1 - margin); in [0, 1)."""
    cost_window: int = 0
    """``cost_mode="per_episode"`` only: J_c is the mean over this many most recent episodes
    that were priced (carried across epochs, as OmniSafe's 10-episode window); 0: the
    epoch's episodes alone."""
    cost_centering: Literal["auto", "none", "budget"] = "auto"
    """What the cost critics learn (as ``LearnerConfig.cost_centering``): "budget" -- the
    cost minus the budget's per-step rate, so that falling is not a free exit; "auto" --
    "budget" for per-episode budgets, "none" for per-step ones."""
    price_policy: Literal["behaviour", "deterministic"] = "behaviour"
    """Which policy's cost moves the multipliers: "behaviour" -- the epoch's exploring
    episodes (actor plus noise, what the buffer holds); "deterministic" -- the noise-free
    episodes of the evaluation (``eval_every``, ``eval_episodes``), the policy that is
    deployed and reported; epochs without an evaluation leave lambda where it is."""
    eval_every: int = 0
    """Every this many epochs, run ``eval_episodes`` noise-free episodes on a separate env
    (seeded per epoch) and record return, cost and length (``"eval"`` in the metrics).
    0: never. Needs an env id or a factory."""
    eval_episodes: int = 1
    """Noise-free episodes per evaluation."""
    cost_target_action: Literal["smoothed", "noise_free"] = "noise_free"
    """The action the cost critics bootstrap on: "noise_free" -- mu'(s'), the target actor's
    own action (the cost of the policy that acts, without exploration); "smoothed" -- the
    reward twins' a~' with target-policy smoothing noise (TD3's trick against
    overestimating Q_r, which for a cost critic learns the cost of a noisier policy)."""

    # ---- checkpoints -----------------------------------------------------------------------
    checkpoint_every: int = 50
    """Write a checkpoint every this many epochs (and after the last); 0: after the last only.
    Needs ``out_dir``. A checkpoint holds the replay buffer (its filled part), so it grows to
    about 170 MB for a million Walker2d transitions."""
    env_state: Literal["auto", "pickle", "reseed"] = "auto"
    """How a checkpoint captures the env for an exact resume (as ``LearnerConfig.env_state``,
    with epochs for rollouts): "pickle" -- the env is pickled with the checkpoint and episodes
    run across epochs; "reseed" -- every epoch starts with ``reset(seed=f(seed, epoch))``
    (episodes are cut, and bootstrapped, at epoch ends); "auto" -- "pickle" for the
    neuromodulation envs, "reseed" for the rest."""

    def __post_init__(self) -> None:
        _positive_int(self, "total_env_steps", "num_envs", "epoch_steps", "torch_threads")
        _positive_int(self, "batch_size", "buffer_size", "policy_delay", "pid_d_delay")
        _in_range(self, "gamma", 0.0, 1.0, hi_open=False)
        _in_range(self, "tau", 0.0, 1.0, lo_open=True, hi_open=False)
        for name in ("actor_lr", "critic_lr", "lambda_lr", "obs_clip", "lambda_max"):
            _positive(self, name)
        _positive(self, "updates_per_step")
        for name in ("exploration_noise", "target_noise", "target_noise_clip", "lambda_init"):
            _nonnegative(self, name)
        for name in ("pid_kp", "pid_ki", "pid_kd"):
            _nonnegative(self, name)
        _in_range(self, "pid_p_ema", 0.0, 1.0)
        _in_range(self, "pid_d_ema", 0.0, 1.0)
        if self.max_grad_norm is not None:
            _positive(self, "max_grad_norm")
        if not (isinstance(self.learning_starts, int) and self.learning_starts >= 0):
            _fail("learning_starts", self.learning_starts, "an integer >= 0")
        _check_shared(self)
        _one_of(self, "matmul_precision", ("fp32", "bf16"))
        _one_of(self, "activation", ("tanh", "relu"))
        _check_choices(self)
        _check_price(self)
        _one_of(self, "price_policy", ("behaviour", "deterministic"))
        _one_of(self, "cost_target_action", ("smoothed", "noise_free"))
        if self.price_policy == "deterministic" and self.eval_every == 0:
            _fail(
                "eval_every",
                0,
                'an integer > 0 with price_policy="deterministic" (the noise-free episodes '
                "it prices)",
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON-able), with ``algo``."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return {"algo": self.algo, **d}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TD3LagConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        data.pop("algo", None)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            _fail(unknown[0], data[unknown[0]], f"one of the fields of {cls.__name__}")
        if "hidden_sizes" in data:
            data["hidden_sizes"] = tuple(data["hidden_sizes"])
        return cls(**data)

    @property
    def steps_per_update(self) -> int:
        """Env steps per epoch (the unit ``total_env_steps`` is rounded up to)."""
        return self.num_envs * self.epoch_steps


CONFIGS: dict[str, type[LearnerConfig] | type[TD3LagConfig]] = {
    "ppo_lag": PPOLagConfig,
    "a2c_lag": A2CLagConfig,
    "td3_lag": TD3LagConfig,
}
"""The algorithm name in a checkpoint or scenario file -> its config class."""


# ---- validation helpers ------------------------------------------------------------------------
def _fail(name: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"learner.{name}: {value!r} is not allowed (allowed: {allowed})")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _positive(cfg: LearnerConfig, name: str) -> None:
    v = getattr(cfg, name)
    if not (_number(v) and v > 0):
        _fail(name, v, "a finite number > 0")


def _nonnegative(cfg: LearnerConfig, name: str) -> None:
    v = getattr(cfg, name)
    if not (_number(v) and v >= 0):
        _fail(name, v, "a finite number >= 0")


def _positive_int(cfg: LearnerConfig, *names: str) -> None:
    for name in names:
        v = getattr(cfg, name)
        if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            _fail(name, v, "an integer > 0")


def _in_range(
    cfg: LearnerConfig,
    name: str,
    lo: float,
    hi: float,
    *,
    lo_open: bool = False,
    hi_open: bool = True,
) -> None:
    v = getattr(cfg, name)
    ok = _number(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
        _fail(name, v, f"a number in {lb}{lo}, {hi}{rb}")


def _one_of(cfg: LearnerConfig, name: str, options: tuple[str, ...]) -> None:
    v = getattr(cfg, name)
    if v not in options:
        _fail(name, v, ", ".join(options))


def _check_shared(cfg: Any) -> None:
    """The checks every learner config shares: checkpoints, seed, network sizes."""
    if not (isinstance(cfg.checkpoint_every, int) and cfg.checkpoint_every >= 0):
        _fail("checkpoint_every", cfg.checkpoint_every, "an integer >= 0")
    if not (isinstance(cfg.seed, int) and cfg.seed >= 0):
        _fail("seed", cfg.seed, "an integer >= 0")
    if not cfg.hidden_sizes or not all(isinstance(h, int) and h > 0 for h in cfg.hidden_sizes):
        _fail("hidden_sizes", cfg.hidden_sizes, "a non-empty tuple of integers > 0")
    object.__setattr__(cfg, "hidden_sizes", tuple(cfg.hidden_sizes))


def _nonneg_int(cfg: Any, *names: str) -> None:
    for name in names:
        v = getattr(cfg, name)
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            _fail(name, v, "an integer >= 0")


def _check_price(cfg: Any) -> None:
    """The price's settings every learner shares: error clip, warm-up, cost window,
    centring and evaluation."""
    if cfg.lambda_error_clip is not None:
        _positive(cfg, "lambda_error_clip")
    if cfg.lambda_adam_clip is not None:
        _positive(cfg, "lambda_adam_clip")
    if _number(cfg.lambda_init) and _number(cfg.lambda_max) and cfg.lambda_init > cfg.lambda_max:
        _fail("lambda_init", cfg.lambda_init, f"<= lambda_max ({cfg.lambda_max:g})")
    _nonneg_int(cfg, "lambda_warmup", "cost_window", "eval_every")
    m = cfg.budget_margin
    if isinstance(m, bool) or not isinstance(m, int | float) or not (0.0 <= m < 1.0):
        _fail("budget_margin", m, "a number in [0, 1)")
    _positive_int(cfg, "eval_episodes")
    _one_of(cfg, "cost_centering", ("auto", "none", "budget"))
    if cfg.cost_window and cfg.cost_mode != "per_episode":
        _fail("cost_window", cfg.cost_window, '0 with cost_mode "per_step"')


def centering(cfg: Any) -> str:
    """The run's cost centring, "auto" resolved: "budget" for per-episode budgets."""
    if cfg.cost_centering != "auto":
        return cfg.cost_centering
    return "budget" if cfg.cost_mode == "per_episode" else "none"


def _check_choices(cfg: Any) -> None:
    """The option fields every learner config shares, the device and the budgets."""
    _one_of(cfg, "cost_mode", ("per_step", "per_episode"))
    _one_of(cfg, "cost_scale", ("budget", "none"))
    _one_of(cfg, "accountant", ("dual_ascent", "pid"))
    _one_of(cfg, "lambda_optimizer", ("sgd", "adam"))
    _one_of(cfg, "env_state", ("auto", "pickle", "reseed"))
    if not isinstance(cfg.device, str) or not (
        cfg.device in ("auto", "cpu") or cfg.device.startswith("cuda")
    ):
        _fail("device", cfg.device, '"auto", "cpu" or "cuda[:n]"')
    if cfg.budgets is not None:
        if not isinstance(cfg.budgets, dict) or not cfg.budgets:
            _fail("budgets", cfg.budgets, "None or a non-empty mapping of channel to budget")
        for name, d in cfg.budgets.items():
            if not (isinstance(d, int | float) and math.isfinite(d) and d >= 0):
                _fail(f"budgets.{name}", d, "a finite number >= 0")
        object.__setattr__(cfg, "budgets", {str(k): float(v) for k, v in cfg.budgets.items()})


__all__ = [
    "CONFIGS",
    "NEUROMOD_BUDGETS",
    "WALKER_BUDGETS",
    "A2CLagConfig",
    "ConfigError",
    "LearnerConfig",
    "PPOLagConfig",
    "TD3LagConfig",
]

"""One typed config tree for every process: paper defaults, a TOML file, CLI overrides.

Every process reads the same `RunConfig`; each uses the sections it needs.  Precedence:
dataclass defaults (the paper's values, docs/SPEC.md) < TOML file < `--set section.key=value`.
Unknown keys and values of the wrong type are errors that name the key.
"""
from __future__ import annotations

import dataclasses
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A config file or override names an unknown key or holds a value of the wrong type."""


ALGOS = ("rpf", "dqn")             # agent.algo: ensemble RPF, or the DQN baseline (K=1, no prior)
SAFE_RULE_CHOICES = ("registered", "paper")   # eval.safe_rule (policy/registered_rule.py)
POLICY_RULES = ("greedy", "safe")  # eval.policy: argmax of the ensemble mean, or SPEC §3's safe rule
INITS = ("keras", "torch")         # agent.init: the networks' and priors' draw (learner/network.py)


@dataclass
class EnvConfig:
    """SPEC §1-2: the SUMO highway and the MDP."""
    n_lanes: int = 3
    lane_width: float = 3.2
    start_zone: float = 1000.0          # vehicles are spread over [0, start_zone]
    road_length: float = 7000.0          # >= start_zone + 35 m/s * 100 s + margin
    n_vehicles: int = 25
    v_min: float = 15.0
    v_max: float = 35.0
    ego_v_max: float = 25.0
    ego_start_speed: float = 25.0
    ego_length: float = 16.0
    ego_width: float = 2.55
    car_length: float = 4.8
    min_insert_gap: float = 30.0
    sensor_range: float = 200.0
    max_steps: int = 100
    step_length: float = 1.0
    lc_duration: float = 4.0
    t_gap: float = 2.5
    a_emergency: float = 4.5
    r_col: float = -10.0
    r_near: float = -10.0
    r_lc: float = -1.0
    # false: r_lc only when a lane change starts; lateral commands during one are ignored and free
    # (SPEC §1).  true: r_lc for every lateral command, mid-change included (the authors' code).
    lc_cost_mid_change: bool = False
    # Vehicle types (highway/sumo_net.py writes them as SUMO vTypes).  The SUMO driver's
    # headway tau is t_gap.  The ego's accel/decel match the agent's actions (+1, -4 m/s^2).
    car_width: float = 1.8
    min_gap: float = 2.5
    car_accel: float = 2.6
    car_decel: float = 4.5
    car_emergency_decel: float = 9.0
    car_tau: float = 1.0
    ego_accel: float = 1.0
    ego_decel: float = 4.0
    ego_emergency_decel: float = 4.0
    sumo_seed: int = 0                   # SUMO's --seed (nothing random is left in the models)


@dataclass
class AgentConfig:
    """SPEC §3: network, ensemble RPF, Double DQN update, DQN baseline, safe policy."""
    algo: str = "rpf"                    # "rpf" (K members + prior) or "dqn" (K=1, no prior)
    n_members: int = 10
    prior_scale: float = 50.0
    gamma: float = 0.99
    lr: float = 5e-4
    batch_size: int = 32
    huber_delta: float = 10.0
    target_update_period: int = 20_000
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 1_000_000
    # The safe policy's threshold (policy/threshold.py).  0: the model's calibrated one (the run's
    # newest during training), or the paper's 0.02 where nothing is calibrated; > 0: this value everywhere.
    c_v_safe: float = 0.0
    c_v_min: float = 0.01
    torch_threads: int = 1
    init: str = "keras"                  # "keras" (SPEC §5, the authors' fans) or "torch" (nn.Linear's default)
    # only one of exactly equivalent actions is offered (policy/legal_actions.py): to the actors'
    # choice and the Double-DQN argmax and max on s'.  The default since issue 25's ablation (arm L2
    # won, docs/SPEC.md §6), for DQN too; false: every action, as the build before it
    legal_actions: bool = True

    @property
    def k(self) -> int:
        """Members actually trained: 1 for the DQN baseline."""
        return 1 if self.algo == "dqn" else self.n_members

    @property
    def beta(self) -> float:
        """Prior scale actually used: 0 for the DQN baseline."""
        return 0.0 if self.algo == "dqn" else self.prior_scale


@dataclass
class TransportConfig:
    """Zenoh sessions: peer mode, explicit endpoints, no multicast scouting."""
    replay_listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    learner_listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7448"])
    connect: list[str] = field(default_factory=list)   # extra endpoints to connect to
    multicast_scouting: bool = False
    namespace: str = "rpf"                 # prefix of every key expression
    block_close_s: float = 5.0             # a BLOCK sender stuck this long closes its link
    query_timeout_s: float = 5.0           # default timeout of status queries
    # Across hosts (docs/distributed.md): tls/HOST:PORT endpoints, checked against a CA
    # the operator makes; and Zenoh user/password authentication.  "" = off (loopback only).
    tls_root_ca: str = ""                  # PEM of the CA that signed the services' certificates
    tls_certificate: str = ""              # this process's certificate, for its tls/ listen endpoints
    tls_private_key: str = ""              # and its private key
    auth_user: str = ""                    # user name this process presents to its peers
    auth_password_file: str = ""           # file whose first line is its password
    auth_dictionary_file: str = ""         # user:password lines it accepts from peers


@dataclass
class ReplayConfig:
    """Replay service: ring buffer with per-member Bernoulli(p_add) masks."""
    capacity: int = 500_000
    p_add: float = 0.5                     # RPF's bootstrap; the DQN baseline stores every transition (membership_p)
    learning_starts: int = 50_000
    samples_per_insert: float = 1.0        # K-member updates per inserted transition; <=0: no limit
    error_buffer: float = 1000.0           # Reverb-style slack around the ratio
    prefetch: int = 32                     # batches in flight or ready for the learner; 8 left the
                                           # learner waiting 8.7% vs 3.9% at 32 (bench_system, 2 cores)
    max_message_bytes: int = 16 * 1024 * 1024
    snapshot_interval_s: float = 600.0
    wal: bool = True                       # write-ahead log: an insert is acknowledged once logged (replay/wal.py)
    wal_fsync: bool = True                 # fsync it before each group of acks (off: survives a process crash only)
    snapshot_path: str = ""                # "" -> <run_dir>/replay/snapshot.bin
    restore: bool = True                   # load the snapshot at start if there is one
    writer_window: int = 4                 # unacknowledged messages a ReplayWriter may have
    writer_resend_s: float = 3.0           # resend messages the service has not received by then
    max_pending: int = 4096                # received messages waiting for the rate limiter
    prefault: bool = True                  # touch all buffer memory at start (first touch is slow)


@dataclass
class ActorConfig:
    n_actors: int = 2
    send_every: int = 100                   # flush a batch at episode end or every N steps
    weights_timeout_s: float = 120.0        # give up (exit 1) when no weights arrive by then
    max_shard_lag: int = 2000               # learner shards: act on an ensemble only if its parts' versions
                                            # (updates) are this close (actors/weights_client.py)
    # append a digest of every acknowledged transition and each applied weights version to
    # RUN_DIR/audit/ (wire/audit.py): the chaos test's end-to-end exactly-once check
    audit_acked: bool = False


@dataclass
class LearnerConfig:
    total_transitions: int = 5_000_000
    broadcast_every: int = 100              # transitions' worth of updates between weight broadcasts
                                            # (update_every = 1: updates)
    # one update per n inserted transitions, on a batch n x agent.batch_size per member: the samples
    # drawn per transition (the replay ratio) stay, the target sync and the broadcasts stay every
    # as many transitions, and an update's fixed cost is paid once per n (update_plan; docs/training.md)
    update_every: int = 1
    device: str = "cpu"                     # "cpu": the fast path; "cuda" or "cuda:<i>": the torch path
                                            # on that GPU (learner/device_update.py)
    checkpoint_every: int = 50_000          # transitions between checkpoints
    target_helper: bool = True              # a helper process runs the target pass ahead (needs the
                                            # shared-memory batches of a co-located replay, x86-64,
                                            # and agent.torch_threads = 1)
    shards: int = 1                         # learner processes the K members are split over
                                            # (wire/shards.py); rpf-train starts them all
    shard: int = 0                          # which one this process is (rpf-learner --shard i/N)


@dataclass
class EvalConfig:
    """rpf-eval.  The test episodes are fixed (highway/episode_seeds.py); the periodic evaluator
    evaluates every checkpoint, so learner.checkpoint_every is the evaluation interval."""
    n_episodes: int = 100
    policy: str = "greedy"                  # "greedy" (mean Q) or "safe"
    safe_rule: str = "registered"           # the safe policy's rule: "registered" (SPEC §6's decision, with the
                                            # model's CKPT_STEM.safe_rule.json; the paper's rule where it has
                                            # none) or "paper" (the paper's rule at c_v_safe)
    safe_policy: bool = True                # rpf-eval --watch, greedy: also the safe policy at each ensemble
                                            # checkpoint's calibrated threshold (a second history row)
    # value calibration (evaluation/value_calibration.py): the first N of the evaluated test episodes
    # run on to value_horizon steps, a Monte-Carlo reference of the start state's value; 0: none
    value_episodes: int = 20
    value_horizon: int = 460                # gamma^460 = 0.0098: the untaken tail is worth <= ~1
    poll_s: float = 5.0                     # rpf-eval --watch: seconds between looks for checkpoints
    cache_dir: str = ""                     # SUMO-driver return cache; "" -> <run_dir>/eval
    gif_fps: float = 4.0                    # frames (= simulated seconds) per second in GIFs


@dataclass
class TensorBoardConfig:
    """TensorBoard event files in RUN_DIR/tb (common/tensorboard_log.py): the learner's training
    curves and the evaluator's test curves, both against transitions."""
    enabled: bool = True                    # false: no event files at all
    every: int = 10_000                     # training curves: one point per this many transitions


@dataclass
class MetricsConfig:
    """Prometheus: every process serves /metrics on host:port (prometheus-client)."""
    host: str = "127.0.0.1"                 # bind address; 0.0.0.0 only where a scraper on another host needs it
    port: int = 0                           # this process's port; 0: no endpoint
    base_port: int = 9400                   # rpf-train: replay base, learner +1, eval +2, launcher +3,
                                            # actor i +10+i, learner shard i > 0 +200+i; 0: none


@dataclass
class RunConfig:
    run_dir: str = "runs/default"
    # Every wire message carries it and every role refuses another run's (wire/messages.py).
    # rpf-train makes one for a new run and keeps it in the run's config.toml; "" = unnamed
    # (processes started by hand or by compose with the same config still agree on it).
    run_id: str = ""
    # The run seed (SPEC §5): it alone sets every random stream of a run: the networks' and
    # priors' initialisation, each actor's episode seeds and member draws, the replay's masks
    # and sampling.  Runs with different seeds differ in all of them (agent_seed, actor_entropy, replay_entropy).
    seed: int = 0
    log_level: str = "INFO"
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    tensorboard: TensorBoardConfig = field(default_factory=TensorBoardConfig)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert a TOML value or CLI string to the field's type, or raise ConfigError."""
    origin = typing.get_origin(tp)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if isinstance(value, str):
            value = [v for v in value.split(",") if v] if value else []
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return [_coerce(v, item_tp, key) for v in value]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or value == "none":
            return None
        return _coerce(value, args[0], key)
    try:
        if tp is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
                return True
            if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
                return False
            raise ValueError(value)
        if tp is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError(value)
            return int(value.replace("_", "")) if isinstance(value, str) else int(value)
        if tp is float:
            if isinstance(value, bool):
                raise ValueError(value)
            return float(value)
        if tp is str:
            if not isinstance(value, str):
                raise ValueError(value)
            return value
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected {getattr(tp, '__name__', tp)}, got {value!r}") from None
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


def _apply(obj: Any, data: dict[str, Any], prefix: str) -> None:
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"unknown config key {full!r}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{full}: expected a table, got {value!r}")
            _apply(current, value, full + ".")
        else:
            setattr(obj, key, _coerce(value, hints[key], full))


def _nest(dotted: str, value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    parts = dotted.split(".")
    cur = out
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> RunConfig:
    """Defaults, then the TOML file at `path`, then `key.path=value` overrides."""
    cfg = RunConfig()
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {p} is not valid TOML: {e}") from None
        _apply(cfg, data, "")
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, value = item.split("=", 1)
        _apply(cfg, _nest(key.strip(), value.strip()), "")
    validate(cfg)
    return cfg


# Where each random stream of a run comes from: numpy SeedSequence entropy (or torch's seed).
ACTOR_STREAM, REPLAY_STREAM = 0, 2   # actors keep stream 0: the seed-0 episodes stay as they were


def agent_seed(run_seed: int) -> int:
    """torch.Generator seed of the networks' and priors' initialisation."""
    return int(run_seed)


def actor_entropy(run_seed: int, actor_id: int, start_transitions: int = 0) -> list[int]:
    """numpy SeedSequence entropy of actor `actor_id` (its episode seeds, member draws, exploration).
    `start_transitions`: the run's transition count when this actor process started acting; a
    restarted or resumed actor thus gets a fresh stream instead of replaying the episodes its
    first process began with (0, a run's first start: the stream as it always was)."""
    return [ACTOR_STREAM, int(actor_id), int(run_seed)] + ([int(start_transitions)] if start_transitions else [])


def replay_entropy(run_seed: int) -> list[int]:
    """numpy SeedSequence entropy of the replay service (membership masks and sampling)."""
    return [REPLAY_STREAM, int(run_seed)]


@dataclass(frozen=True)
class UpdatePlan:
    """The per-update settings as `learner.update_every = n` makes them (n = 1: the config's own).
    Why one place: replay samples the batch and limits updates, the learner syncs its target and
    broadcasts, and all four must agree, or the replay ratio silently changes."""
    batch_size: int              # per member per update: agent.batch_size * n
    updates_per_insert: float    # the rate limiter's ratio: replay.samples_per_insert / n (<= 0: no limit)
    target_update_period: int    # updates between target syncs: agent.target_update_period / n
    broadcast_every: int         # updates between broadcasts: ceil(learner.broadcast_every / n)


def update_plan(cfg: RunConfig) -> UpdatePlan:
    n = cfg.learner.update_every
    spi = cfg.replay.samples_per_insert
    return UpdatePlan(batch_size=cfg.agent.batch_size * n, updates_per_insert=spi / n if spi > 0 else spi,
                      target_update_period=cfg.agent.target_update_period // n,
                      broadcast_every=-(-cfg.learner.broadcast_every // n))


DEVICE_PATTERN = re.compile(r"cpu|cuda(:[0-9]+)?")


def membership_p(cfg: RunConfig) -> float:
    """The probability that a transition joins each member's data: replay.p_add for RPF's
    bootstrap; 1 for the DQN baseline, whose plain replay memory holds every transition (SPEC §5)."""
    return 1.0 if cfg.agent.algo == "dqn" else cfg.replay.p_add


RUN_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{0,64}")


def _check_agent_numbers(a: AgentConfig) -> None:
    """The update's numbers: each in the range where the update it feeds is defined (a NaN fails
    every comparison, so it fails here too)."""
    inf = float("inf")
    checks = (
        ("prior_scale", 0 <= a.prior_scale < inf, "a finite number >= 0 (0: members without a prior)"),
        ("gamma", 0 <= a.gamma < 1, "in [0, 1)"),
        ("lr", 0 < a.lr < inf, "a finite number > 0"),
        ("batch_size", a.batch_size >= 1, ">= 1"),
        ("huber_delta", 0 < a.huber_delta < inf, "a finite number > 0"),
        ("target_update_period", a.target_update_period >= 1, ">= 1 update"),
        ("eps_start", 0 <= a.eps_start <= 1, "in [0, 1]"),
        ("eps_end", 0 <= a.eps_end <= 1, "in [0, 1]"),
        ("eps_decay_steps", a.eps_decay_steps >= 0, ">= 0 transitions"),
        ("c_v_min", 0 <= a.c_v_min < inf, "a finite number >= 0"),
        ("torch_threads", a.torch_threads >= 1, ">= 1"),
    )
    for key, ok, rule in checks:
        if not ok:
            raise ConfigError(f"agent.{key} must be {rule}, got {getattr(a, key)}")


def validate(cfg: RunConfig) -> None:
    """Cross-field checks that a type alone cannot express."""
    if cfg.agent.init not in INITS:
        raise ConfigError(f"agent.init: expected one of {INITS}, got {cfg.agent.init!r}")
    if cfg.agent.algo not in ALGOS:
        raise ConfigError(f"agent.algo: expected one of {ALGOS}, got {cfg.agent.algo!r}")
    if cfg.seed < 0:
        raise ConfigError(f"seed must be >= 0, got {cfg.seed}")
    if not RUN_ID_PATTERN.fullmatch(cfg.run_id):
        raise ConfigError(f"run_id: at most 64 letters, digits, '-' or '_', got {cfg.run_id!r}")
    if cfg.agent.n_members < 1:
        raise ConfigError(f"agent.n_members must be >= 1, got {cfg.agent.n_members}")
    _check_agent_numbers(cfg.agent)
    if not 0.0 < cfg.replay.p_add <= 1.0:
        raise ConfigError(f"replay.p_add must be in (0, 1], got {cfg.replay.p_add}")
    n = cfg.learner.update_every
    if n < 1:
        raise ConfigError(f"learner.update_every must be >= 1 transition per update, got {n}")
    if cfg.agent.target_update_period % n:
        raise ConfigError(f"learner.update_every = {n} must divide agent.target_update_period "
                          f"({cfg.agent.target_update_period}): the target syncs every as many transitions")
    if cfg.learner.broadcast_every < 1:
        raise ConfigError(f"learner.broadcast_every must be >= 1, got {cfg.learner.broadcast_every}")
    if not DEVICE_PATTERN.fullmatch(cfg.learner.device):
        raise ConfigError(f"learner.device: expected 'cpu', 'cuda' or 'cuda:<index>', got {cfg.learner.device!r}")
    if cfg.replay.capacity < cfg.agent.batch_size * n:
        raise ConfigError(f"replay.capacity {cfg.replay.capacity} < batch size {cfg.agent.batch_size * n}")
    if not (cfg.agent.c_v_safe >= 0 and cfg.agent.c_v_safe < float("inf")):
        raise ConfigError(f"agent.c_v_safe must be 0 (the model's calibrated threshold) or a positive number, "
                          f"got {cfg.agent.c_v_safe}")
    if cfg.eval.policy not in POLICY_RULES:
        raise ConfigError(f"eval.policy: expected one of {POLICY_RULES}, got {cfg.eval.policy!r}")
    if cfg.eval.safe_rule not in SAFE_RULE_CHOICES:
        raise ConfigError(f"eval.safe_rule: expected one of {SAFE_RULE_CHOICES}, got {cfg.eval.safe_rule!r}")
    if cfg.eval.value_episodes < 0 or cfg.eval.value_horizon < 1:
        raise ConfigError(f"eval.value_episodes must be >= 0 and eval.value_horizon >= 1, got "
                          f"{cfg.eval.value_episodes} and {cfg.eval.value_horizon}")
    if not 1 <= cfg.learner.shards <= cfg.agent.k:
        raise ConfigError(f"learner.shards must be in 1..K={cfg.agent.k} (each shard owns at least one member), "
                          f"got {cfg.learner.shards}")
    if cfg.actor.max_shard_lag < 0:
        raise ConfigError(f"actor.max_shard_lag must be >= 0 updates, got {cfg.actor.max_shard_lag}")
    if not 0 <= cfg.learner.shard < cfg.learner.shards:
        raise ConfigError(f"learner.shard must be in 0..{cfg.learner.shards - 1} (learner.shards - 1), "
                          f"got {cfg.learner.shard}")
    if cfg.tensorboard.every < 1:
        raise ConfigError(f"tensorboard.every must be >= 1 transition, got {cfg.tensorboard.every}")
    for key in ("port", "base_port"):
        if not 0 <= getattr(cfg.metrics, key) <= 65535:
            raise ConfigError(f"metrics.{key} must be a TCP port in 1..65535 or 0 (none), "
                              f"got {getattr(cfg.metrics, key)}")


def to_dict(cfg: RunConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def save_config_text(cfg: RunConfig) -> str:
    """The resolved config as TOML text."""
    import tomli_w

    return tomli_w.dumps(to_dict(cfg))


def save_config(cfg: RunConfig, path: str | Path) -> None:
    """Write the resolved config as TOML (what a run actually used)."""
    Path(path).write_text(save_config_text(cfg))


def add_config_args(parser: Any) -> None:
    """The two config flags every command shares."""
    parser.add_argument("--config", help="TOML file (sections as in RunConfig)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="override, e.g. --set agent.lr=1e-4 (repeatable)")


def env_config(options: dict[str, Any], base: EnvConfig | None = None) -> EnvConfig:
    """An EnvConfig from keyword options (gym.make("rpf/Highway-v0", n_vehicles=10, ...)) on top
    of `base` (default: the paper's), read exactly as a TOML [env] table: an unknown key or a
    value of the wrong type raises the same ConfigError, naming env.<key>.  `base` is not changed."""
    run = RunConfig(env=dataclasses.replace(base) if base is not None else EnvConfig())
    _apply(run, {"env": dict(options)}, "")
    validate(run)
    return run.env

"""Typed parameters: one pydantic model per ``params.yaml`` section, validated once at the CLI edge.

Unknown keys fail, and every error names the field and the offending value, e.g.
``train.epochs: Input should be greater than 0 (got -3)``. Components own their defaults; a missing
section or key takes the default below, so ``params.yaml`` only needs what differs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hil import paths

if TYPE_CHECKING:
    from hil import components as cc

Vec3 = tuple[float, float, float]
TileName = Literal["1x1", "2x2"]
BagFormat = Literal["ros1", "ros2", "mcap"]


class ConfigError(ValueError):
    """A params file or override that does not validate; the message names field and value."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TrackerNoise(_Section):
    """Simulated VIVE-style tracker: jitter, smooth distortion over the room, dropouts, glitches.

    ``jitter_m`` / ``distortion_m`` are per-axis standard deviations (m); ``distortion_length_m`` the
    field's length scale; rates are per sample. Used by ``hil.capture.tracker.track``.
    """

    rate_hz: float = Field(90.0, gt=0)
    jitter_m: float = Field(0.0005, ge=0)
    jitter_rad: float = Field(0.002, ge=0)
    distortion_m: float = Field(0.003, ge=0)
    distortion_length_m: float = Field(1.5, gt=0)
    dropout_rate: float = Field(0.002, ge=0, le=1)
    glitch_rate: float = Field(0.001, ge=0, le=1)
    glitch_m: float = Field(0.05, ge=0)


class DtecFrame(_Section):
    """Where the training environment's (Unity) origin sits in the world: unknown to calibration."""

    origin: Vec3 = (1.2, -0.4, 0.0)
    yaw_deg: float = 12.0


class DemoSet(_Section):
    """A batch of simulated demonstrations of one task."""

    name: str
    location: Vec3
    tile: TileName = "2x2"
    count: int = Field(5, ge=1)
    n_cells: int = Field(1, ge=1)
    seed: int = 0
    site: str = "site-a"
    demonstrator: str = "worker-1"


class CalibrationRecording(_Section):
    """How each site's calibration recording is made: one per site that has demo sets.

    A calibration belongs to the room it is recorded in (tracker distortion, training-environment
    origin), so every site of ``demos.sets`` gets its own recording. It is made at the site's first
    set location (the grid in that room) unless ``locations`` names another cell for that site.
    """

    tile: TileName = "2x2"
    readings: int = Field(728, ge=5)
    seed: int = 7  # combined with the site name: every site's recording has its own noise
    outlier_rate: float = Field(0.01, ge=0, le=0.5)
    hold_rotation_deg: float = Field(0.15, ge=0, le=5)  # jig orientation error per hold (std per axis)
    locations: dict[str, Vec3] = {}  # site -> calibrated cell (upper-left corner, world m)


class DemosParams(_Section):
    """``demos`` stage: fill the lake with the paper's demonstration sets."""

    format: BagFormat = "ros1"
    poor_share: float = Field(0.2, ge=0, le=1)
    noise: TrackerNoise = TrackerNoise()
    dtec: DtecFrame = DtecFrame()
    sets: list[DemoSet] = [
        DemoSet(name="d1", location=(2.95, 1.5, 2.0), tile="2x2", seed=1),
        DemoSet(name="d2", location=(2.95, 1.5, 2.0), tile="1x1", seed=2, demonstrator="worker-2"),
        DemoSet(
            name="d3", location=(3.5, 1.5, 2.0), tile="2x2", seed=3, site="site-b", demonstrator="worker-3"
        ),
    ]
    calibration: CalibrationRecording = CalibrationRecording()

    def sites(self) -> list[str]:
        """The sites of ``sets``, in order of first appearance: each gets one calibration recording."""
        return list(dict.fromkeys(s.site for s in self.sets))

    def calibration_location(self, site: str, default: Vec3 | None = None) -> Vec3:
        """Where ``site``'s calibration is recorded (:func:`calibration_location`)."""
        return calibration_location(self.calibration, self.sets, site, default)


def calibration_location(
    recording: CalibrationRecording,
    sets: Sequence[DemoSet],
    site: str,
    default: Sequence[float] | None = None,
) -> Vec3:
    """Where ``site``'s calibration is recorded: ``recording.locations[site]``, else the site's first
    set location, else ``default``; a site with none of these is a :class:`ValueError`."""
    if site in recording.locations:
        return recording.locations[site]
    first = next((s.location for s in sets if s.site == site), None)
    if first is not None:
        return first
    if default is not None:
        return (float(default[0]), float(default[1]), float(default[2]))
    sites = list(dict.fromkeys(s.site for s in sets))
    raise ValueError(
        f"site {site!r} has no demo set and no demos.calibration.locations entry; sites: {sites}"
    )


class LakeParams(_Section):
    """The demonstration lake: a directory (default) or ``s3://bucket/prefix``."""

    url: str = "data/lake"
    endpoint_url: str | None = None
    min_demos: int = Field(5, ge=1)
    near_radius_m: float = Field(0.8, gt=0)
    retries: int = Field(3, ge=0)  # per S3 request, after the first attempt (botocore standard mode)
    timeout_s: float = Field(20.0, gt=0)  # S3 connect and read timeout per attempt
    workers: int = Field(8, ge=1)  # threads reading demo metadata when listing the lake
    cache_dir: str | None = ".cache/lake"  # local copies of S3 demo metadata (keyed by ETag); null = off


class IngestParams(_Section):
    """``ingest`` stage: which pose stream to read (None = found automatically; see hil/ingest/)."""

    topic: str | None = None
    field: str | None = None
    child_frame: str | None = None


class CalibrateParams(_Section):
    """``calibrate`` stage: DTEC -> world fit (see hil/calibration.py)."""

    method: Literal["robust", "paper"] = "robust"
    outlier_threshold_m: float = Field(0.01, gt=0)
    correction: bool = True  # GP correction of the rigid fit's residuals (method "robust+gp")
    correction_length_m: float = Field(1.5, gt=0)  # GP length scale of the residual field
    correction_amplitude_m: float = Field(0.003, gt=0)  # GP prior amplitude (expected distortion)
    correction_noise_m: float = Field(0.0005, gt=0)  # noise of a location's mean residual


class TrajectoryParams(_Section):
    """Smoothing, segmentation and resampling (see hil/trajectory.py)."""

    filter: Literal["adaptive", "savgol", "none"] = "adaptive"
    window: float = Field(0.1, gt=0)  # seconds: the adaptive filter's longest window / savgol's length
    threshold_m: float = Field(0.002, gt=0)
    steps_per_primitive: int = Field(32, ge=4)
    spike_m: float = Field(0.01, gt=0)  # a sample this far from its running median is a tracker glitch
    interp: Literal["linear", "cubic"] = "linear"


class DatasetSpec(_Section):
    """A federated dataset: demo sets (by name) and/or a lake query, moved to a target task."""

    sets: list[str] = []
    tile: TileName | None = None
    near: Vec3 | None = None
    radius_m: float | None = None
    site: str | None = None
    demonstrator: str | None = None
    demo_ids: list[str] = []
    target: Vec3 = (2.95, 1.5, 2.0)
    target_tile: TileName = "2x2"
    target_yaw_deg: float = 0.0  # yaw of the target grid (rotated grids: assemble.transform se3)


class AssembleParams(_Section):
    transform: Literal["eq1", "se3"] = "se3"
    set_radius_m: float = Field(0.05, gt=0)  # a demo set's demos lie within this of its declared location
    clearance_m: float = Field(0.005, ge=0)  # measured tile must clear the target grid by this in transit
    contact_tol_m: float = Field(0.005, ge=0)  # allowed flange penetration while lower/release (noise)
    datasets: dict[str, DatasetSpec] = {
        "D1": DatasetSpec(sets=["d1"]),
        "D2": DatasetSpec(sets=["d1", "d2"]),
        "D3": DatasetSpec(sets=["d1", "d2", "d3"]),
    }


class TrainParams(_Section):
    """``train`` stage: flat, as users set it (``dvc exp run -S train.epochs=50``). The component
    configs (:mod:`hil.components`, which own the components' defaults and ranges) are built from
    these fields in one place, the methods below (:meth:`vae`, :meth:`ppca`, :meth:`gru`, ...)."""

    datasets: list[str] = ["D1", "D2", "D3"]
    epochs: int = Field(500, ge=1)
    latent_dim: int = Field(8, ge=1)
    hidden: int = Field(128, ge=1)
    lr: float = Field(3e-3, gt=0)
    beta: float = Field(1e-3, ge=0)
    batch_size: int = Field(64, ge=1)
    folds: int = Field(5, ge=2)
    sampled_folds: int = Field(
        1, ge=0
    )  # folds per primitive scored on the model's samples (hil/train/scores.py)
    seed: int = 0
    gru_hidden: int = Field(32, ge=1)
    gru_epochs: int = Field(1000, ge=1)
    # Sequencer loss per next-token class: "balanced" weighs each by its inverse frequency (a rare
    # optional step such as `adjust` is decided by its observation, not outvoted by how seldom it is).
    gru_class_weight: Literal["balanced", "none"] = "balanced"
    # The sequencer of every trained dataset learns from its own demos' primitive sequences and those
    # of these datasets (deduplicated by demo id): which primitive comes next does not depend on the
    # tile or the location, so a task with few demos learns e.g. an `adjust` another site's worker
    # needed. [] = each dataset's own demos only.
    sequencer_pool: list[str] = ["D1", "D2", "D3"]
    samples: int = Field(16, ge=1)
    sample_prior: Literal["aggregate", "standard"] = "aggregate"  # what VAE samples draw z from
    gmr_components: int = Field(6, ge=1)
    ridge: Annotated[float, Field(ge=0)] | Literal["auto"] = "auto"
    # Demonstrated strategies (hil.skills.strategies): demos whose tilt/insert paths lie within this RMS
    # distance of each other are one way of doing the task; 0 = one strategy for all.
    strategy_primitives: list[str] = ["tilt", "insert"]
    strategy_threshold_m: float = Field(0.15, ge=0)
    # The policy's samples are truncated to what the grid lets through: in tilt/insert/level a sample
    # whose tile passes deeper than this into a T-bar of its cell is redrawn inside the model, up to
    # feasible_candidates samples (hil.skills.feasibility); null = the model's samples as drawn.
    max_grid_penetration_m: Annotated[float, Field(ge=0)] | None = 0.02
    feasible_candidates: int = Field(16, ge=1)

    # The component configs (hil.components imported lazily: reading params imports no skills).
    def vae(self) -> cc.VAEConfig:
        """The reactive VAE's config (every primitive's model in the policy)."""
        from hil.components import VAEConfig

        return VAEConfig(
            epochs=self.epochs,
            latent_dim=self.latent_dim,
            hidden=self.hidden,
            lr=self.lr,
            beta=self.beta,
            batch_size=self.batch_size,
            ridge=self.ridge,
            sample_prior=self.sample_prior,
        )

    def ppca(self) -> cc.PPCAConfig:
        """The PPCA baseline's config (the VAE's latent size and ridge)."""
        from hil.components import PPCAConfig

        return PPCAConfig(latent_dim=self.latent_dim, ridge=self.ridge)

    def gmr(self) -> cc.GMRConfig:
        """The GMR baseline's config."""
        from hil.components import GMRConfig

        return GMRConfig(n_components=self.gmr_components)

    def mean(self) -> cc.MeanConfig:
        """The mean-trajectory baseline's config (its defaults: no params of its own)."""
        from hil.components import MeanConfig

        return MeanConfig()

    def gru(self) -> cc.GRUConfig:
        """The GRU sequencer's config."""
        from hil.components import GRUConfig

        weight = None if self.gru_class_weight == "none" else self.gru_class_weight
        return GRUConfig(epochs=self.gru_epochs, hidden=self.gru_hidden, class_weight=weight)

    def hmm(self) -> cc.HMMConfig:
        """The HMM sequencer baseline's config (its defaults: no params of its own)."""
        from hil.components import HMMConfig

        return HMMConfig()

    def reactive(self, kind: str) -> cc.ComponentConfig:
        """The config of the reactive model ``kind`` (``vae``, ``ppca``, ``gmr``, ``mean``)."""
        return _component(kind, {"vae": self.vae, "ppca": self.ppca, "gmr": self.gmr, "mean": self.mean})

    def sequencer(self, kind: str) -> cc.ComponentConfig:
        """The config of the sequencer ``kind`` (``gru``, ``hmm``)."""
        return _component(kind, {"gru": self.gru, "hmm": self.hmm})


def _component(kind: str, builders: Mapping[str, Callable[[], cc.ComponentConfig]]) -> cc.ComponentConfig:
    if kind not in builders:
        raise ValueError(f"train params configure no component {kind!r}; known: {sorted(builders)}")
    return builders[kind]()


class RobotParams(_Section):
    """The arm: URDF (default: the shipped KR120), base pose in the world, tool (TCP) offset."""

    urdf: str | None = None
    # 1.8-1.9 m from the default cells: at (3.2, 0.7) the forearm and wrist go through the T-bar grid.
    base: Vec3 = (3.6, -0.6, 0.0)
    base_yaw_deg: float = 0.0
    tool_frame: str = "tool0"
    tcp_offset_m: float = Field(0.2, ge=0)  # keeps the wrist (link_5) under the flanges during the insert
    seed_deg: tuple[float, float, float, float, float, float] = (-107.0, -16.0, -114.0, 0.0, 40.0, 107.0)
    wrist_joint: int | None = Field(4, ge=0)  # index of the wrist-bend joint (A5) for singularity checks
    wrist_singular_deg: float = Field(2.0, ge=0)
    limit_margin_deg: float = Field(1.0, ge=0)
    max_jump_deg: float = Field(15.0, gt=0)  # a larger joint step between waypoints is a branch switch
    ik_tolerance_m: float = Field(1e-5, gt=0)
    velocity_scale: float = Field(0.9, gt=0, le=1)  # share of the URDF joint velocity limits used
    joint_force_nm: float = Field(20000.0, gt=0)  # motor force for position control (URDF effort is 0)

    @property
    def urdf_path(self) -> Path:
        """The arm's URDF file: ``urdf``, or the shipped KR120 when it is not set."""
        return Path(self.urdf) if self.urdf else paths.kr120_urdf()


class ExecuteParams(_Section):
    datasets: list[str] = ["D1", "D3"]
    trials: int = Field(50, ge=1)
    seed: int = 0
    key_frames: int = Field(3, ge=0)  # failed trials per task with a rendered key frame (report)
    locations: dict[str, Vec3] = {"original": (2.95, 1.5, 2.0), "new": (3.5, 1.5, 2.0)}
    tile: TileName = "2x2"
    pickup_noise_m: float = Field(0.01, ge=0)
    calibration_noise_m: float = Field(0.0005, ge=0)
    success_tolerance_m: float = Field(0.005, gt=0)
    level_tolerance_deg: float = Field(1.0, gt=0)
    # The robot's pick-up stand (a lift table; tile centre, world, m), ~1.9 m from the base like the cells
    # (closer, the folded forearm pokes into the tile). Not the DTEC worker's stand at (2.0, 0.4, 1.0):
    # the KR120 cannot hold a tile tool-z-up that low.
    stand: Vec3 = (2.4, 0.9, 1.75)
    # IK waypoints per second of the object path; 80 Hz resolves the fast wrist roll (A5 ~ -7 deg) while
    # the level squares the tile's yaw, which at 20 Hz steps past robot.max_jump_deg.
    control_rate_hz: float = Field(80.0, gt=0)
    approach_m: float = Field(0.12, gt=0)  # the tool comes up to the tile (and retracts) this far, along z
    approach_s: float = Field(1.0, gt=0)
    # Tile-to-grid clearance the path is pushed out to during tilt/insert/level (0 = off; see
    # hil.robot.clearance.clear_grid): a learned path is millimetres off the demonstrations.
    clearance_m: float = Field(0.003, ge=0)
    # The last this far (m) of the tile's descent onto the flanges is vertical, at the path's own final
    # pose (hil.robot.object_path.final_approach): above the 38 mm T-bar webs, with margin. 0 = off.
    final_approach_m: float = Field(0.05, ge=0)
    # A sample whose tile path ends farther than this from the cell's target placement is rejected
    # before anything moves (a model far outside its demonstrations can put the tile at another cell).
    placement_check_m: float = Field(0.02, gt=0)
    # A sample whose tile path, after clear_grid, still passes up to this far into a T-bar (m) is
    # executed: the physics pushes the tile along the bar and places it (bench/forecast_proxies.py, on
    # cells neither Table 3 nor the coverage map uses: 26 of 26 placed up to 20 mm, 35 of 35 up to
    # 40 mm). Deeper, the sample is replaced. 0 = any touch is replaced.
    graze_tolerance_m: float = Field(0.02, ge=0)
    # The grid as installed, off its design position (the task's location, from the building model) by
    # this much (world, m): the physics has the grid there, the robot's own model of the world does
    # not. Zero on a grid installed as designed; ``hil task --ifc`` measures it by AprilTag and
    # corrects the task's location (hil/bim/tags.py).
    site_offset_m: Vec3 = (0.0, 0.0, 0.0)
    # Latent samples a policy trial may draw: a sample the robot's checks reject (the arm cannot plan
    # it, its tile path goes deeper into a T-bar than graze_tolerance_m after clear_grid, its arm
    # would touch the grid or the stand) is replaced by the next, before anything moves (1 = never).
    draws: int = Field(8, ge=1)
    # Samples of the policy put through the robot's checks before a task's trials, for its predicted
    # P(success) (hil/robot/forecast.py). 0 = no forecast.
    forecast_samples: int = Field(8, ge=0)
    # Sampled trials per demonstrated strategy that choosing the strategy puts through the robot's
    # checks: of the strategies whose mean path passes, the one accepted most often on its first
    # sample is executed (hil/robot/sources.py choose_strategy). 0 = the most demonstrated that passes.
    strategy_samples: int = Field(4, ge=0)
    robot: RobotParams = RobotParams()


class RuntimeParams(_Section):
    """Where the stages' independent work runs: the fits of training, the execution trials, the
    ingest of each bag (Prefect tasks on a task runner). Results do not depend on it.

    ``local``: ``workers`` processes on this machine. ``dask``: a Dask cluster, the scheduler at
    ``dask_address`` (``$HIL_DASK_ADDRESS`` overrides it), or a local Dask cluster of ``workers``
    processes when there is none.
    """

    task_runner: Literal["local", "dask"] = "local"
    workers: int = Field(2, ge=1)
    dask_address: str | None = None


class DemoSets(_Section):
    """The declared demo sets alone (``demos.sets``), for stages that resolve set names."""

    sets: list[DemoSet] = []


class AssembleConfig(_Section):
    """What assembly reads: the ``assemble`` and ``trajectory`` sections and the declared demo sets
    (``demos.sets``, for datasets that name sets). Nothing else of the params reaches it."""

    assemble: AssembleParams = AssembleParams()
    trajectory: TrajectoryParams = TrajectoryParams()
    demos: DemoSets = DemoSets()


class TaskParams(_Section):
    """What ``hil task`` asks of a learned skill before it executes a new task."""

    # No trial runs when the forecast's P(success) (hil/robot/forecast.py) is below this: the task
    # abstains and requests demonstrations instead.
    min_success_probability: float = Field(0.8, ge=0, le=1)
    abstain_request: int = Field(5, ge=1)  # demonstrations requested when it abstains


class Params(_Section):
    """All of ``params.yaml``."""

    demos: DemosParams = DemosParams()
    lake: LakeParams = LakeParams()
    ingest: IngestParams = IngestParams()
    calibrate: CalibrateParams = CalibrateParams()
    trajectory: TrajectoryParams = TrajectoryParams()
    assemble: AssembleParams = AssembleParams()
    train: TrainParams = TrainParams()
    execute: ExecuteParams = ExecuteParams()
    task: TaskParams = TaskParams()
    runtime: RuntimeParams = RuntimeParams()

    @model_validator(mode="after")
    def _names_resolve(self) -> Params:
        known = {s.name for s in self.demos.sets}
        unknown_sites = sorted(set(self.demos.calibration.locations) - set(self.demos.sites()))
        if unknown_sites:
            raise ValueError(
                f"demos.calibration.locations names sites without demo sets {unknown_sites}; "
                f"sites: {self.demos.sites()}"
            )
        for name, spec in self.assemble.datasets.items():
            missing = [s for s in spec.sets if s not in known]
            if missing:
                raise ValueError(
                    f"assemble.datasets.{name}.sets names unknown demo sets {missing}; known: {sorted(known)}"
                )
        for key, names in (
            ("train.datasets", self.train.datasets),
            ("train.sequencer_pool", self.train.sequencer_pool),
            ("execute.datasets", self.execute.datasets),
        ):
            unknown = [d for d in names if d not in self.assemble.datasets]
            if unknown:
                raise ValueError(
                    f"{key} names undeclared datasets {unknown}; declared: {sorted(self.assemble.datasets)}"
                )
        return self


def _format_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        got = e.get("input")
        shown = "" if isinstance(got, (dict, list)) and not loc else f" (got {got!r})"
        lines.append(f"{loc or 'params'}: {e['msg']}{shown}")
    return "; ".join(lines)


def _set_dotted(d: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    cur = d
    for k in keys[:-1]:
        nxt = cur.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{dotted}: {k!r} is not a section")
        cur = nxt
    cur[keys[-1]] = value


def parse_overrides(overrides: list[str] | None) -> dict[str, Any]:
    """``["train.epochs=100", "execute.trials=5"]`` -> nested dict; values parsed as YAML."""
    out: dict[str, Any] = {}
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: must look like section.key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key or any(not k for k in key.split(".")):
            raise ConfigError(f"--set {item!r}: the key before '=' must be a dotted name like train.epochs")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({_yaml_problem(e)})") from None
        _set_dotted(out, key, value)
    return out


def _yaml_problem(e: yaml.YAMLError) -> str:
    """One line for a YAML error: its problem and position (PyYAML's message spans several lines)."""
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    mark = getattr(e, "problem_mark", None)
    return (
        f"{problem} at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else str(problem)
    )


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def params_from_dict(raw: dict[str, Any], source: str = "params") -> Params:
    try:
        return Params.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(f"{source}: {_format_error(e)}") from None


def read_params_file(path: Path) -> dict[str, Any]:
    """The raw mapping in a params file; :class:`ConfigError` naming the file and the reason when it
    is missing, not a file, not UTF-8, not YAML or not a mapping of sections."""
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such params file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a params file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start} is {e.object[e.start]:#04x})") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the params file ({e.strerror or e})") from None
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {_yaml_problem(e)}") from None
    if loaded is not None and not isinstance(loaded, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections, got {type(loaded).__name__}")
    return loaded or {}


def load_params(path: str | Path | None = None, overrides: list[str] | None = None) -> Params:
    """Read and validate params, applying ``key=value`` overrides.

    ``path`` names a params file, which must exist. Without it the project's ``params.yaml`` is read
    when there is one, else the built-in defaults apply (:func:`default_params_missing` tells).
    """
    p = Path(path) if path is not None else paths.params_file()
    raw = read_params_file(p) if path is not None or p.exists() else {}
    raw = _merge(raw, parse_overrides(overrides))
    return params_from_dict(raw, source=str(p))


def default_params_missing(path: str | Path | None) -> bool:
    """Whether ``load_params(path)`` uses the built-in defaults: no file named, and no params.yaml."""
    return path is None and not paths.params_file().exists()


def flatten(params: BaseModel | dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted ``{"train.epochs": 500, ...}`` for MLflow and reports; lists stay as short strings."""
    d = params.model_dump(mode="json") if isinstance(params, BaseModel) else params
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out

"""Every parameter of the toy-car experiment in one place.

Values the paper states are marked "paper". The others the paper leaves open;
they start from the calibration of a private feasibility study
(shared/reference/toy-car-calibration.md) and were measured again here; the
example's README says why each was chosen.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, get_args, get_type_hints

# the choices of TrainConfig's string fields (checked when a config is made)
PedSampling = Literal["in_batch", "stratified"]
# the names of train.HIERARCHICAL_SCHEDULES
Schedule = Literal["paper", "polynomial", "polynomial2", "geometric", "default", "staged"]
FlatNormalization = Literal["per_row", "per_block"]
Precision = Literal["fp32", "bf16"]
AccRows = Literal["all", "not_visible"]


@dataclass(frozen=True)
class EnvConfig:
    dt: float = 0.05  # paper
    straight: float = 7.0  # stadium straights [m]
    radius: float = 2.5  # centerline radius of the turns [m]
    lane_offset: float = -0.4  # outer lane centre, lateral offset (negative = outside)
    road_half_width: float = 0.8  # off road when |lateral| of the rear axle exceeds this
    wheelbase: float = 0.30  # L [m]
    rear_overhang: float = 0.075  # the car's rectangle runs from -0.075 to wheelbase + 0.075 along its heading
    front_overhang: float = 0.075
    car_width: float = 0.25
    init_progress: float = 0.0  # paper: fixed initial progress
    lateral_jitter: float = 0.2  # paper
    heading_jitter: float = 0.1  # paper [rad]
    speed_range: tuple[float, float] = (1.2, 1.9)  # paper [m/s]
    ped_radius: float = 0.30  # pedestrian disk [m]
    ped_margin: float = 0.10  # paper: 10% radius margin in d_ped
    ped_progress_into_top: float = 3.5  # the crosswalk: 3.5 m into the top straight, on the outer lane
    trigger_distance: float = 1.15  # the pedestrian appears when the progress gap front-edge -> centre falls to this
    visible_time: float = 3.0  # paper [s]
    event_probability: float = 0.3  # pedestrian event per rollout
    max_accel: float = 4.0  # action bounds applied by the env (the expert never exceeds 3)
    max_tau: float = 1.5


@dataclass(frozen=True)
class ExpertConfig:
    lookahead: float = 0.8  # pure-pursuit lookahead on the lane [m]
    tau_limit: float = 1.0
    v_max: float = 2.1  # speed reference: min(v_max, sqrt(lat_acc / curvature ahead))
    lat_acc: float = 1.2
    preview: float = 1.0  # curvature preview distance [m]
    speed_gain: float = 1.0
    accel_limit: float = 1.5  # nominal |a| bound
    ou_theta: float = 1.0  # OU mean reversion [1/s]
    ou_std_a: float = 0.08  # stationary std of the OU noise on a [m/s^2]
    ou_std_tau: float = 0.02  # ... and on tau
    brake_range: tuple[float, float] = (-3.0, -2.0)  # paper
    stop_speed: float = 0.05  # braking until v falls below this, then hold at rest while visible


@dataclass(frozen=True)
class ConstraintConfig:
    a_max: float = 2.5  # paper: total-acceleration bound
    brake_clip: float = 4.0  # B's bound -v^2/(2 d) is clipped at -brake_clip
    d_floor: float = 1e-3  # d_ped is floored here before dividing


@dataclass(frozen=True)
class TrainConfig:
    hidden: tuple[int, ...] = (512, 512, 512, 512)  # paper
    batch: int = 2000  # paper
    outer: int = 15  # paper
    inner: int = 5000  # paper
    lr: float = 1e-3  # Adam; the paper names neither optimizer nor learning rate
    weight_decay: float = 1e-7  # paper
    ped_batch: int = 256  # visible-pedestrian rows drawn per step for block B (stratified), see README
    # B's rows per step: "in_batch" (the visible rows of the uniform batch) or "stratified" (ped_batch of their own)
    ped_sampling: PedSampling = "in_batch"
    inner_lr_final: float = 0.1  # lr factor at the end of each inner loop (cosine from 1); see README
    schedule: Schedule = "paper"  # hierarchical penalties (B | A): see train.HIERARCHICAL_SCHEDULES
    flat_normalization: FlatNormalization = "per_row"  # "per_row": A and B rows weigh the same ("treated equally")
    precision: Precision = "fp32"  # "bf16": the network under bfloat16 autocast (AMX on this CPU); the rest float32
    # block A's rows: "all" (every dataset row, the paper's problem) or "not_visible" (only the rows without a
    # visible pedestrian: a diagnostic, A neither pulls nor weighs on the rows B constrains; examples/toy_car/lanes.py)
    acc_rows: AccRows = "all"
    # lexalm only: the default's inexact regime lexalm.Ladder with these settings, "KEY=VALUE,..." (e.g. "growth=1";
    # "": the default's own); the checkpoint records it with the rest
    ladder: str = ""

    def __post_init__(self) -> None:
        for name, kind in get_type_hints(TrainConfig).items():
            choices = get_args(kind)
            if choices and isinstance(choices[0], str) and getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {list(choices)}, got {getattr(self, name)!r}")
        counts = {"batch": self.batch, "outer": self.outer, "inner": self.inner, "ped_batch": self.ped_batch}
        for name, value in {**counts, **{f"hidden[{k}]": h for k, h in enumerate(self.hidden)}}.items():
            if value < 1:
                raise ValueError(f"{name} must be a positive int, got {value}")
        ladder_settings(self.ladder)
        if not self.lr > 0 or not self.weight_decay >= 0 or not 0 < self.inner_lr_final <= 1:
            raise ValueError(f"need lr > 0, weight_decay >= 0, 0 < inner_lr_final <= 1; got {self.lr}, "
                             f"{self.weight_decay}, {self.inner_lr_final}")  # fmt: skip


def ladder_settings(text: str) -> dict[str, bool | int | float]:
    """``TrainConfig.ladder``'s ``KEY=VALUE,...`` as :class:`lexalm.Ladder`'s keyword arguments (``true`` or ``false``
    a bool, an integer value an int, another a float), checked by building one.

    Raises:
        ValueError: a pair that is not ``KEY=VALUE``, or what ``Ladder`` refuses (an unknown key, a value out of range).
    """
    from lexalm import Ladder

    kw: dict[str, bool | int | float] = {}
    flags = {"true": True, "false": False}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        try:
            word = value.strip().lower()
            if word in flags:
                kw[key.strip()] = flags[word]
            else:
                kw[key.strip()] = int(value) if word.lstrip("-").isdigit() else float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError(f"ladder takes KEY=VALUE pairs separated by commas (e.g. growth=1), got {item!r}")
    try:
        Ladder(**kw)
    except (TypeError, ValueError) as err:
        raise ValueError(f"ladder: {err}") from None
    return kw


@dataclass(frozen=True)
class Config:
    preset: str = "paper"
    env: EnvConfig = field(default_factory=EnvConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    constraints: ConstraintConfig = field(default_factory=ConstraintConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    demos: int = 1000  # paper
    demo_time: float = 16.0  # paper [s]
    heldout_demos: int = 100  # for the BC error
    rollouts: int = 2000  # paper
    eval_time: float = 13.0  # paper [s]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def preset(name: str) -> Config:
    """``paper``: the appendix exactly. ``quick``: the whole comparison in minutes on a 2-core CPU.
    ``tiny``: seconds, for the tests."""
    if name == "paper":
        return Config()
    if name == "quick":
        return Config(preset="quick", train=TrainConfig(hidden=(128, 128), inner=1000))
    if name == "tiny":
        return Config(
            preset="tiny",
            train=TrainConfig(hidden=(16, 16), batch=200, outer=2, inner=5, ped_batch=32),
            demos=20,
            heldout_demos=5,
            rollouts=50,
            demo_time=12.0,
            eval_time=12.0,
        )
    raise ValueError(f"unknown preset {name!r}; choose paper, quick or tiny")

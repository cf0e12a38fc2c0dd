"""Presets of ``lasil-pyg synth``: network, demand, timing and recording defaults."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

PNEUMA_TYPE_MIX: dict[str, float] = {
    "car": 0.52, "motorcycle": 0.28, "taxi": 0.13,
    "medium_vehicle": 0.03, "bus": 0.02, "heavy_vehicle": 0.01,
}
"""Share of each vehicle type in pNEUMA (normalised names, see ``features.VEHICLE_TYPES``)."""


@dataclass(frozen=True)
class GridSpec:
    """A ``netgenerate --grid`` town: ``nx`` x ``ny`` junctions ``length`` m apart.

    Junctions are named ``A0 .. <col><row>`` (netgenerate's naming); the interior ones
    (not on the outer ring) get traffic lights. ``one_way_rows`` / ``one_way_cols`` list
    streets made one-way (rows eastbound, columns northbound) by removing the reverse edges.
    """

    nx: int
    ny: int
    length: float
    attach_length: float
    max_lanes: int = 2
    speed: float = 13.89
    tls_cycle: int = 90
    one_way_rows: tuple[int, ...] = ()
    one_way_cols: tuple[int, ...] = ()


@dataclass(frozen=True)
class Preset:
    """Defaults of one preset (every field can be overridden on the command line)."""

    name: str
    grid: GridSpec | None
    days: int = 4
    periods_per_day: int = 2
    period_minutes: float = 5.0
    warmup_s: float = 180.0
    step_length: float = 0.2
    frame_dt: float = 0.4
    veh_per_hour: float = 6000.0
    fringe_share: float = 0.8
    lateral_resolution: float = 0.8
    noise_sigma_m: float = 0.15
    noise_tau_s: float = 0.6
    types_per_class: int = 12
    type_mix: dict[str, float] = field(default_factory=lambda: dict(PNEUMA_TYPE_MIX))
    demand_share: float = 1.0
    """Share of the vehicles of given demand (``--routes``) kept (seeded thinning)."""
    demand_max_per_hour: float | None = None
    """Cap on the kept rate of given demand (vehicles/h): a denser recording keeps less."""
    speed_scale: float = 1.0
    """Scale of every driver's desired-speed factor (see ``drivers.sample_population``)."""

    def to_dict(self) -> dict:
        return asdict(self)


TOWN = Preset(
    name="town",
    grid=GridSpec(nx=7, ny=5, length=110.0, attach_length=80.0, tls_cycle=90,
                  one_way_rows=(2,), one_way_cols=(3,)),
    days=4, periods_per_day=2, period_minutes=5.0, warmup_s=120.0,
    step_length=0.4, frame_dt=0.4, veh_per_hour=4200.0,
)

PRESETS: dict[str, Preset] = {
    # ~35 junctions, 15 signalised, mixed 1-2 lane streets, two one-way streets:
    # ~150-250 vehicles at once; 4 days x 2 periods x 5 min at 0.4 s frames (tens of MB);
    # SUMO steps of 0.4 s (reaction times 0.4-1.2 s) keep a run within a couple of minutes.
    "town": TOWN,
    # The results benchmark (issue 10): the town's network and demand with pNEUMA-length
    # 15-minute periods, so the 800 s long-term protocol is not clipped; 6 days x 2 periods:
    # 4 training days, one validation day (held out by the data module), one test day.
    "bench": replace(TOWN, name="bench", days=6, period_minutes=15.0),
    # 4 x 3 grid, 2 lights, tens of vehicles, 1-minute periods: seconds end to end (tests).
    "tiny": Preset(
        name="tiny",
        grid=GridSpec(nx=4, ny=3, length=100.0, attach_length=60.0, tls_cycle=40),
        days=2, periods_per_day=2, period_minutes=1.0, warmup_s=50.0,
        step_length=0.2, frame_dt=0.2, veh_per_hour=1800.0, types_per_class=4,
    ),
    # The real downtown network with its recorded demand (--net, --routes: e.g.
    # ../shared/data/athens/15.net.xml.gz + routes15.rou.xml.gz): 2 days (train, test) of
    # 2 x 5 min after 60 s of filling, 0.4 s frames (--frame-dt 0.04 for pNEUMA's, 10x the
    # size). SUMO's junctions pass less than Athens drivers do, so the recorded demand is
    # thinned to at most 17,500 vehicles/h (half of period 15's) and drivers aim below the
    # limit (speed_scale); see README's realism table.
    "downtown": Preset(name="downtown", grid=None, days=2, periods_per_day=2,
                       period_minutes=5.0, warmup_s=60.0, step_length=0.4, frame_dt=0.4,
                       demand_max_per_hour=17500.0, speed_scale=0.6),
    # A user network (--net) with generated or given (--routes) demand: pNEUMA frames.
    "net": Preset(name="net", grid=None, days=4, periods_per_day=2, period_minutes=5.0,
                  warmup_s=180.0, step_length=0.2, frame_dt=0.04, veh_per_hour=3000.0),
}

"""The campaign file: the runs of one survey area and their shared inputs, validated on load.

``kls-fusion campaign CAMPAIGN.yaml``::

    campaign:
      output: out/campaign          # the campaign output folder (--out overrides)
      origin_lla: [48.1, 11.6, 520.0]  # the shared map frame; default: the first run's config
      output_crs: 0                 # every run's frame.output_crs and the tiles' CRS (0 = map ENU)
      control: control.csv          # optional: control items shared by all runs (kls_fusion.io.control)
      control_crs: EPSG:4979        # the control file's CRS (default: the output CRS)
      tiling: {tile_size_m: 50.0}
      adjustment:
        model: offset               # offset (3 per run) or offset_rotation (3 + 3 per run)
        datum_sigma_m: 0.05         # prior 1-sigma of a run's offset (its GNSS datum)
        rotation_sigma_deg: 0.05    # prior 1-sigma of a run's rotation
        match_distance_m: 0.1       # features of two runs farther apart along the normal are not matched
        feature_sigma_floor_m: 0.003  # a feature's 1-sigma along its normal is at least this
        max_plane_extent_m: 8.0     # object planes are cut into cubes of this size (0 = no cut)
        max_pair_spread_m: 0.01     # a shared plane is compared where two runs' co-located features agree
                                    # about their mean offset within this RMS (one surface, not two layers)
        min_shared_planes: 3        # fewer shared planes: the run is adjusted by its prior alone
    runs:
      - name: car_morning           # unique; the run's folder OUT/runs/<name>
        bag: bags/car_morning       # a bag or recorder session folder
        config: config/car.yaml

Relative paths are relative to the campaign file's folder.  Every error names the file and the key
(``runs[2].config``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from kls_fusion.errors import ConfigError

ADJUSTMENT_MODELS = ("offset", "offset_rotation")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_KEYS = {"campaign", "runs"}
_CAMPAIGN_KEYS = {"output", "origin_lla", "output_crs", "control", "control_crs", "tiling", "adjustment"}
_RUN_KEYS = {"name", "bag", "config"}


@dataclass(frozen=True)
class AdjustmentSpec:
    """The campaign adjustment's settings (see the module docstring for the units)."""

    model: str = "offset"
    datum_sigma_m: float = 0.05
    rotation_sigma_deg: float = 0.05
    match_distance_m: float = 0.1
    feature_sigma_floor_m: float = 0.003
    max_plane_extent_m: float = 8.0
    max_pair_spread_m: float = 0.01
    match_angle_deg: float = 5.0
    match_radius_m: float = 1.5
    min_shared_planes: int = 3
    iterations: int = 3


@dataclass(frozen=True)
class RunSpec:
    """One run: its unique name, bag (or recorder session folder) and parameter YAML."""

    name: str
    bag: Path
    config: Path


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign file; ``source``: the file it was read from."""

    runs: tuple[RunSpec, ...]
    source: Path
    output: Path | None = None
    origin_lla: tuple[float, float, float] | None = None
    output_crs: int | str = 0
    control: Path | None = None
    control_crs: int | str | None = None
    tile_size_m: float = 50.0
    adjustment: AdjustmentSpec = field(default_factory=AdjustmentSpec)


def _fail(source: Path, key: str, message: str) -> ConfigError:
    return ConfigError(f"campaign file {source}: {key}: {message}")


def _mapping(value: object, source: Path, key: str, allowed: set[str]) -> dict[str, object]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(source, key, f"must be a mapping, got {type(value).__name__}")
    unknown = sorted(set(map(str, value)) - allowed)
    if unknown:
        raise _fail(source, key, f"unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(allowed))})")
    return {str(k): v for k, v in value.items()}


def _path(value: object, source: Path, key: str, *, must_exist: bool = True) -> Path:
    if not isinstance(value, str) or not value:
        raise _fail(source, key, f"must be a path, got {value!r}")
    path = Path(value).expanduser()
    if not path.is_absolute():
        path = source.parent / path
    if must_exist and not path.exists():
        raise _fail(source, key, f"{path} does not exist")
    return path


def _number(value: object, source: Path, key: str, *, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(source, key, f"must be a number, got {value!r}")
    if positive and not value > 0:
        raise _fail(source, key, f"must be positive, got {value!r}")
    return float(value)


def _crs(value: object, source: Path, key: str) -> int | str:
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise _fail(source, key, f"must be an EPSG code or a CRS string, got {value!r}")
    return value


def _runs(value: object, source: Path) -> tuple[RunSpec, ...]:
    if not isinstance(value, list) or not value:
        raise _fail(source, "runs", "must be a non-empty list of {name, bag, config}")
    runs: list[RunSpec] = []
    seen: set[str] = set()
    for i, item in enumerate(value):
        key = f"runs[{i}]"
        entry = _mapping(item, source, key, _RUN_KEYS)
        for k in sorted(_RUN_KEYS - set(entry)):
            raise _fail(source, f"{key}.{k}", "missing")
        name = entry["name"]
        if not isinstance(name, str) or not _NAME.match(name):
            raise _fail(source, f"{key}.name", f"must be letters, digits, '_', '-', '.', got {name!r}")
        if name in seen:
            raise _fail(source, f"{key}.name", f"{name!r} is used by another run")
        seen.add(name)
        runs.append(RunSpec(name, _path(entry["bag"], source, f"{key}.bag"),
                            _path(entry["config"], source, f"{key}.config")))
    return tuple(runs)


def _adjustment(value: object, source: Path) -> AdjustmentSpec:
    defaults = AdjustmentSpec()
    names = set(AdjustmentSpec.__dataclass_fields__)
    entry = _mapping(value, source, "campaign.adjustment", names)
    kwargs: dict[str, object] = {}
    for name, given in entry.items():
        key = f"campaign.adjustment.{name}"
        if name == "model":
            if given not in ADJUSTMENT_MODELS:
                raise _fail(source, key, f"must be one of {', '.join(ADJUSTMENT_MODELS)}, got {given!r}")
            kwargs[name] = given
        elif isinstance(getattr(defaults, name), int):
            if isinstance(given, bool) or not isinstance(given, int) or given < 1:
                raise _fail(source, key, f"must be a positive integer, got {given!r}")
            kwargs[name] = given
        else:
            kwargs[name] = _number(given, source, key)
    return AdjustmentSpec(**kwargs)  # type: ignore[arg-type]  # each value checked above


def parse_campaign(data: object, source: Path) -> CampaignSpec:
    """A :class:`CampaignSpec` from the parsed YAML ``data`` of the file ``source``."""
    top = _mapping(data, source, "(top level)", _TOP_KEYS)
    camp = _mapping(top.get("campaign"), source, "campaign", _CAMPAIGN_KEYS)
    runs = _runs(top.get("runs"), source)
    origin: tuple[float, float, float] | None = None
    if camp.get("origin_lla") is not None:
        o = camp["origin_lla"]
        if not isinstance(o, list) or len(o) != 3:
            raise _fail(source, "campaign.origin_lla", f"must be [lat_deg, lon_deg, height_m], got {o!r}")
        lat, lon, h = (_number(v, source, "campaign.origin_lla", positive=False) for v in o)
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise _fail(source, "campaign.origin_lla", f"latitude/longitude out of range: {o!r}")
        origin = (lat, lon, h)
    tiling = _mapping(camp.get("tiling"), source, "campaign.tiling", {"tile_size_m"})
    output = camp.get("output")
    return CampaignSpec(
        runs=runs, source=source,
        output=None if output is None else _path(output, source, "campaign.output", must_exist=False),
        origin_lla=origin,
        output_crs=_crs(camp.get("output_crs", 0), source, "campaign.output_crs"),
        control=None if camp.get("control") is None else _path(camp["control"], source, "campaign.control"),
        control_crs=None if camp.get("control_crs") is None else _crs(camp["control_crs"], source,
                                                                         "campaign.control_crs"),
        tile_size_m=_number(tiling.get("tile_size_m", 50.0), source, "campaign.tiling.tile_size_m"),
        adjustment=_adjustment(camp.get("adjustment"), source),
    )


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign YAML (errors name the file and the key)."""
    import yaml

    source = Path(path)
    try:
        text = source.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read campaign file {source}: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"campaign file {source} is not valid YAML: {exc}") from exc
    return parse_campaign(data, source.resolve())

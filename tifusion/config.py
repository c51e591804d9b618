"""Pipeline configuration: composes the options dataclasses each solver defines beside itself.

Each subsystem owns its options (``PreprocessOptions`` in ``solvers/preprocess.py`` and so on);
this module only gathers them into one tree, loads it from TOML and dumps it, so no import runs
from the math back up to the pipeline. Precedence: explicit overrides (the CLI) > file >
defaults. Unknown keys are an error naming the file and the key, never a silent default.

A TOML file mirrors the tree::

    [preprocess]
    sigma_range_m = 0.03

    [rigid_icp]
    iterations = 3
"""

import dataclasses
import json
import sys
import typing
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


class ConfigError(ValueError):
    """A configuration file or override is malformed; the message names the source and the key."""


def _sections():
    """(name, options class) of every subsystem, imported lazily (no Taichi state is touched)."""
    from tifusion.solvers.fusion import FusionOptions
    from tifusion.solvers.graph_build import GraphBuildOptions
    from tifusion.solvers.knn import KNNOptions
    from tifusion.solvers.pcg import PCGOptions
    from tifusion.solvers.preprocess import PreprocessOptions
    from tifusion.solvers.rigid_icp import RigidICPOptions
    from tifusion.solvers.warp import WarpOptions

    from tifusion.solvers.body_binding import BodyBindingOptions
    from tifusion.solvers.body_fit import BodyFitOptions
    from tifusion.solvers.body_refine import BodyRefineOptions
    from tifusion.solvers.joint_motion import JointMotionOptions

    sections = [("preprocess", PreprocessOptions), ("rigid_icp", RigidICPOptions), ("warp", WarpOptions),
                ("graph", GraphBuildOptions), ("pcg", PCGOptions), ("fusion", FusionOptions),
                ("body_knn", KNNOptions), ("body_fit", BodyFitOptions), ("body_refine", BodyRefineOptions),
                ("body_binding", BodyBindingOptions), ("joint_motion", JointMotionOptions)]
    try:
        from tifusion.solvers.warp_solver import WarpSolverOptions

        sections.insert(3, ("warp_solver", WarpSolverOptions))
    except ImportError:
        pass
    return sections


@dataclasses.dataclass
class CapacityOptions:
    """Buffer sizes (counts, not bytes)."""

    surfels: int = 500_000
    """surfel capacity (SurfelWarp: 500 000)"""
    nodes: int = 4096
    """deformation-graph node capacity (SurfelWarp: 4096)"""


@dataclasses.dataclass
class PipelineOptions:
    """Frame-to-frame orchestration of the surfel engine."""

    reinit_every: int = 30
    """frames between reinitialisations (SurfelWarp: 30); 0 turns them off. A reinitialisation
    keeps the surfels observed in the current frame, makes their live positions the new
    reference and resamples the graph with identity transforms."""

    reinit_unexplained: float = 0.02
    """Unitless. Tracking-quality trigger: a reinitialisation also happens when more than this
    fraction of the frame's foreground measurements are left unexplained by the model (neither
    fused into a surfel nor covered by one: ``SurfelFuser``'s candidates) — the mark of a lost
    part, whose new place finds no surfel and often no node. ≤ 0 turns the trigger off. Measured
    on the synthetic sequences at 320x240: a slow squat stays below 0.01, a waving forearm that
    outruns the 3 cm correspondence gate reaches 0.02 within 10 frames of being lost."""

    reinit_min_gap: int = 10
    """Frames. The quality trigger waits at least this long after the previous reinitialisation."""

    solver_min_confidence: float = 0.0
    """Observations. From frame ``solver_confident_after`` on, only surfels with at least this
    confidence enter the warp solver's data term (SurfelWarp: 10 after the first frames). Off
    (0) by default: measured on the slow synthetic squat at 320x240 without noise, gating at 10
    after frame 30 raised the frame-59 error from 1.62 to 3.26 mm — right after a
    reinitialisation the surfels that fill in the revealed surface are the new ones."""

    solver_confident_after: int = 30
    """Frames. Until then every surfel enters the data term (the model has not been seen often
    enough to tell confident surfels from new ones)."""

    min_foreground_fraction: float = 0.005
    """Unitless. A frame whose foreground (after preprocessing) covers less of the image than
    this is skipped with a logged warning (no person in view, a blank or cut-off frame): the
    model is left as it was. 0.005 = 1536 pixels at 640x480."""

    body_mode: str = "track"
    """How the body follows each frame after the first (``tifusion.Reconstructor``): "track"
    fits it to the frame's person points warm-started from the last frame; "joint" solves θ and
    the root translation inside the warp field's Gauss–Newton solve, with on-body nodes on the
    body (section ``joint_motion``); "refine" refines it on the fused surfels; "track+refine"."""

    body_refit_keypoint_m: float = 0.10
    """Metres; 0 turns it off. Tracking-quality trigger of the body ("track" modes): a frame
    whose worst confident BODY_25 keypoint lies farther than this from its tracked joint (in the
    image plane, at the person's depth: pixels × mean depth / f) is fitted again from the
    starting poses and the last body. A limb lost in a fast move (the CMU walk's kick, a swung
    arm) costs the robust objective little — its points become outliers — but its keypoint
    shows it; measured on the walk at 640×480: mean of per-frame
    maxima 18.4 → 13.3 cm (73 frames over 10 cm instead of 108, 15 refits in 150 frames).
    Frames without keypoints are not affected."""

    def validate(self) -> "PipelineOptions":
        if not 0.0 <= self.min_foreground_fraction < 1.0:
            raise ValueError("PipelineOptions.min_foreground_fraction must be in [0, 1), not "
                             f"{self.min_foreground_fraction!r}")
        if self.body_mode not in ("track", "refine", "track+refine", "joint"):
            raise ValueError(f"PipelineOptions.body_mode must be track, joint, refine or track+refine, "
                             f"not {self.body_mode!r}")
        for name in ("reinit_every", "reinit_min_gap", "solver_confident_after"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ValueError(f"PipelineOptions.{name} must be an integer >= 0, not {v!r}")
        for name in ("reinit_unexplained", "solver_min_confidence"):
            v = getattr(self, name)
            if v != v or v in (float("inf"), float("-inf")):
                raise ValueError(f"PipelineOptions.{name} must be finite, not {v!r}")
        v = self.body_refit_keypoint_m
        if not (v == v and 0.0 <= v < float("inf")):
            raise ValueError(f"PipelineOptions.body_refit_keypoint_m must be finite and >= 0, not {v!r}")
        return self


class Config:
    """The whole pipeline configuration: one options object per section, attribute access."""

    def __init__(self, **sections):
        self._names = ["capacity", "pipeline"] + [name for name, _ in _sections()]
        self.capacity = CapacityOptions()
        self.pipeline = PipelineOptions()
        for name, cls in _sections():
            setattr(self, name, cls())
        for name, value in sections.items():
            if name not in self._names:
                raise ConfigError(f"unknown configuration section {name!r}; known: {', '.join(self._names)}")
            setattr(self, name, value)

    # ---- conversion ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {name: dataclasses.asdict(getattr(self, name)) for name in self._names}

    def update(self, tree: dict, source: str = "<overrides>") -> "Config":
        """Apply a nested dict of overrides; unknown sections or keys raise ConfigError."""
        if not isinstance(tree, dict):
            raise ConfigError(f"{source}: expected a table of sections, got {type(tree).__name__}")
        for name, values in tree.items():
            if name not in self._names:
                raise ConfigError(f"{source}: unknown section [{name}]; known: {', '.join(self._names)}")
            if not isinstance(values, dict):
                raise ConfigError(f"{source}: [{name}] must be a table of keys")
            current = getattr(self, name)
            fields = {f.name: f for f in dataclasses.fields(current)}
            hints = typing.get_type_hints(type(current))
            changes = {}
            for key, value in values.items():
                if key not in fields:
                    raise ConfigError(f"{source}: unknown key {name}.{key}; known: {', '.join(fields)}")
                changes[key] = _coerce(value, hints.get(key), f"{source}: {name}.{key}")
            new = dataclasses.replace(current, **changes)
            validate = getattr(new, "validate", None)
            if callable(validate):
                try:
                    validate()
                except ValueError as exc:
                    raise ConfigError(f"{source}: [{name}]: {exc}") from None
            setattr(self, name, new)
        return self

    def set(self, dotted: str, value, source: str = "<command line>") -> "Config":
        """One override ``section.key = value`` (a string value is parsed as TOML, else kept)."""
        if "." not in dotted:
            raise ConfigError(f"{source}: override {dotted!r} must be section.key")
        section, key = dotted.split(".", 1)
        if isinstance(value, str):
            try:
                value = tomllib.loads(f"v = {value}")["v"]
            except tomllib.TOMLDecodeError:
                pass  # a bare word stays a string
        return self.update({section: {key: value}}, source)

    @classmethod
    def load(cls, path) -> "Config":
        """Defaults overridden by a TOML file; errors name the file."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise FileNotFoundError(2, "configuration file not found", str(path)) from None
        try:
            tree = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        return cls().update(tree, str(path))

    def dump_toml(self, with_docs: bool = True) -> str:
        """The configuration as TOML, each key commented with its docstring (units) when known."""
        lines = []
        for name in self._names:
            opts = getattr(self, name)
            lines.append(f"[{name}]")
            docs = _field_docs(type(opts))
            for f in dataclasses.fields(opts):
                v = getattr(opts, f.name)
                if v is None:
                    lines.append(f"# {f.name} = (unset)" + (f"  # {docs[f.name]}" if docs.get(f.name) else ""))
                    continue
                doc = f"  # {docs[f.name]}" if with_docs and docs.get(f.name) else ""
                lines.append(f"{f.name} = {_toml_value(v)}{doc}")
            lines.append("")
        return "\n".join(lines)


def _coerce(value, hint, where):
    """Check a TOML value against the field's annotation (int → float allowed)."""
    if hint is None:
        return value
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is typing.Union or (origin is not None and str(origin) == "types.UnionType"):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} does not fit {hint}")
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if hint is bool and isinstance(value, bool):
        return value
    if hint is str and isinstance(value, str):
        return value
    if hint in (float, int, bool, str):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    if hint is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(value)
    return value


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def _field_docs(cls) -> dict:
    """Attribute docstrings (the string literal after each field) read from the class source."""
    import ast
    import inspect

    try:
        tree = ast.parse(inspect.getsource(cls).lstrip())
    except (OSError, TypeError, SyntaxError):
        return {}
    docs = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(getattr(b, "value", None), ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs

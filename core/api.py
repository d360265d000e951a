"""The Python API: one import for calibrating, monitoring, simulating and evaluating.

    import loopwatch as lw

    data = lw.simulate("demo", seed=0)                   # {recording name: DataFrame}
    fitted = lw.Pipeline.from_toml("paper").calibrate({"ground-E1": data["ground-E1"]})
    records = fitted.monitor({k: data[k] for k in ("flight-healthy", "flight-leak")})
    fitted.save("demo.lwcal")

A thin layer over the functions the CLI calls (``loopwatch.config``,
``loopwatch.calibration``, ``loopwatch.monitor``, ``loopwatch.coverage``,
``loopwatch.scenario``, ``loopwatch.evaluation``, ``loopwatch.fleet_run``): no algorithm lives here. What it adds
is the boundary: the registry is built inside, and recordings may be given as paths,
DataFrames, ``Recording``s, a sequence of them or a mapping name -> one of them; any
other value is a ``DataError`` naming the argument, what was given and what is accepted.
Reference: specs/api.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from os import PathLike
from pathlib import Path
from typing import Any, Callable

from loopwatch.errors import ConfigError, DataError, EstimationError, ParamError
from loopwatch.estimation_error import GUARANTEE

ACCEPTED = ("a path (str or pathlib.Path), a pandas DataFrame, a loopwatch Recording, "
            "or a list or a {name: recording} mapping of them")


def _registry(plugins: Any = None) -> Any:
    """The registry of a ``plugins=`` argument (``loopwatch.registry.registry_from``):
    None, the registered plugins; a list of stage classes, those besides; a registry."""
    from loopwatch.registry import registry_from

    return registry_from(plugins, "plugins")


def _bundled_or_path(value: Any, kind: str, argument: str) -> Path:
    """``value`` as a path; a bare name with no suffix and no folder ("paper", "demo")
    that is not a file names a bundled one (specs/configs/paper.toml)."""
    if not isinstance(value, (str, PathLike)):
        raise ConfigError(f"{argument}: expected a path (str or pathlib.Path), got {_describe(value)}")
    path = Path(value)
    if not path.is_file() and path.suffix == "" and len(path.parts) == 1:
        from importlib import resources

        bundled = Path(str(resources.files("loopwatch.specs").joinpath(kind, f"{path.name}.toml")))
        if bundled.is_file():
            return bundled
    return path


def _describe(value: Any) -> str:
    """What a refused value is, briefly: its type, and a shape or length where it helps."""
    kind = type(value)
    name = kind.__name__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"
    article = "an" if name[0].lower() in "aeiou" else "a"
    if value is None:
        return "None"
    shape = getattr(value, "shape", None)
    if isinstance(shape, tuple):
        return f"{article} {name} of shape {shape}"
    if isinstance(value, (Mapping, list, tuple)):
        return f"{article} {name} of length {len(value)}"
    if isinstance(value, (int, float)):
        return f"{article} {name} ({value!r})"
    return f"{article} {name}"


def _check_path(value: Any, argument: str, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if not isinstance(value, (str, PathLike)):
        raise ConfigError(f"{argument}: got {_describe(value)}; expected a path (str or pathlib.Path)"
                          + (" or None" if none_ok else ""))


def _check_out_folder(value: Any, argument: str) -> None:
    """An output folder: a path that is not an existing file (it was FileExistsError)."""
    _check_path(value, argument)
    if Path(value).exists() and not Path(value).is_dir():
        raise ConfigError(f"{argument}: {value} is a file, not a folder; give a folder to write into")


def _check_whole(value: Any, argument: str, lowest: int, highest: int | None = None, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < lowest or \
            (highest is not None and value > highest):
        bound = f">= {lowest}" if highest is None else f"from {lowest} to {highest}"
        raise ConfigError(f"{argument}: expected a whole number {bound}{' or None' if none_ok else ''}, "
                          f"got {value!r}")


def _check_text(value: Any, argument: str, none_ok: bool = True) -> None:
    if value is None and none_ok:
        return
    if not isinstance(value, str):
        raise ConfigError(f"{argument}: got {_describe(value)}; expected a str{' or None' if none_ok else ''}")


def _check_flag(value: Any, argument: str) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{argument}: expected True or False, got {_describe(value)}")


def _check_callable(value: Any, argument: str) -> None:
    if value is not None and not callable(value):
        raise ConfigError(f"{argument}: got {_describe(value)}; expected a function or None")


#: The largest worker count accepted (the CLI's --jobs bound, loopwatch.arguments).
MAX_JOBS = 1024


# ------------------------------------------------------------------ recordings at the boundary


def _recording_items(recordings: Any, names: str | Sequence[str] | None, argument: str
                     ) -> list[tuple[str, str | None, Any]]:
    """(label for messages, name or None, item) per recording given."""
    import pandas as pd

    from loopwatch.recording import Recording

    single = (str, PathLike, pd.DataFrame, Recording)
    if isinstance(recordings, single):
        items: list[tuple[str, str | None, Any]] = [(argument, None, recordings)]
    elif isinstance(recordings, Mapping):
        if not recordings:
            raise DataError(f"{argument}: an empty mapping; expected {ACCEPTED}")
        for key, value in recordings.items():
            if not isinstance(key, str):
                raise DataError(f"{argument}: mapping key {key!r} is {_describe(key)}; keys are recording names (str)")
        if all(not isinstance(v, single) for v in recordings.values()):
            raise DataError(f"{argument}: {_describe(recordings)} whose values are not recordings (a dict of "
                            f"columns? wrap it in pandas.DataFrame(...)); expected {ACCEPTED}")
        if names is not None:
            raise DataError("names: not used with a mapping, whose keys name the recordings")
        items = [(f"{argument}[{k!r}]", k, v) for k, v in recordings.items()]
    elif isinstance(recordings, (list, tuple)):
        if not recordings:
            raise DataError(f"{argument}: an empty {type(recordings).__name__}; expected {ACCEPTED}")
        items = [(f"{argument}[{i}]", None, v) for i, v in enumerate(recordings)]
    else:
        raise DataError(f"{argument}: got {_describe(recordings)}; expected {ACCEPTED}")
    if names is not None:
        given = [names] if isinstance(names, str) else names
        if not isinstance(given, (list, tuple)) or not all(isinstance(n, str) for n in given):
            raise DataError(f"names: got {_describe(names)}; expected a str or a list of str, one per recording")
        if len(given) != len(items):
            raise DataError(f"names: {len(given)} name(s) for {len(items)} recording(s) in {argument}")
        items = [(label, n, v) for (label, _, v), n in zip(items, given)]
    for label, _, value in items:
        if not isinstance(value, single):
            raise DataError(f"{label}: got {_describe(value)}; expected a path (str or pathlib.Path), "
                            "a pandas DataFrame or a loopwatch Recording")
    return items


def as_recordings(recordings: Any, signals: Any, names: str | Sequence[str] | None = None,
                  argument: str = "recordings") -> list[Any]:
    """Validated ``Recording``s from what the API accepts, read with ``signals``.

    A path is read by ``load_recording`` (named by its stem), a DataFrame validated by
    ``recording_from_frame`` (named by ``names``, its mapping key, or ``recording-<i>``),
    a ``Recording`` checked against ``signals``. Errors are DataErrors that start with
    the argument (``recordings[1]: ...``). Two recordings of one name are refused:
    records, coverage and calibration segments are kept per name."""
    import pandas as pd

    from loopwatch.paths import check_name
    from loopwatch.recording import Recording, load_recording, recording_from_frame

    out = []
    for i, (label, name, value) in enumerate(_recording_items(recordings, names, argument)):
        if name is not None:  # a mapping key or names=: the CLI's rule for names, before reading
            given = f"{argument}: mapping key" if isinstance(recordings, Mapping) else f"names[{i}]"
            check_name(name, given, DataError)
        try:
            if isinstance(value, Recording):
                _check_signals(value, signals)
                if name is not None and name != value.name:
                    value = dataclasses.replace(value, name=name)
                out.append(value)
            elif isinstance(value, pd.DataFrame):
                name = name if name is not None else f"recording-{i}"
                out.append(recording_from_frame(value, signals, name=name, source=f"DataFrame {name!r}"))
            else:
                out.append(load_recording(value, signals, name=name))
        except DataError as exc:
            raise DataError(f"{label}: {exc}") from None
        check_name(out[-1].name, f"{label}: recording name", DataError)  # a Recording's own, a file's stem
    seen: dict[str, int] = {}
    for i, rec in enumerate(out):
        if rec.name in seen:
            raise DataError(f"{argument}: recordings {seen[rec.name]} and {i} are both named {rec.name!r}; "
                            "records are kept per name: give each its own (names=, or a mapping)")
        seen[rec.name] = i
    return out


def _check_signals(rec: Any, signals: Any) -> None:
    """A Recording read with another signals mapping has other columns in its arrays."""
    mine = (signals.output, tuple(signals.inputs), tuple(signals.context), signals.regime)
    its = (rec.output_name, tuple(rec.input_names), tuple(rec.context_names), rec.regime_name)
    if mine != its:
        raise DataError(f"Recording {rec.name!r} ({rec.source}) was read with another signals mapping: "
                        f"output, inputs, context, regime = {its}, the pipeline's are {mine}")


# ------------------------------------------------------------------ the pipeline


class Pipeline:
    """A validated pipeline configuration (specs/config.md), ready to calibrate.

    Build it with ``Pipeline.from_toml(path)`` or ``Pipeline.from_dict(mapping)``; every
    stage and its parameters are checked against the registered plugins then, not at
    calibration. ``plugins``: stage classes to use besides the registered plugins (each
    under its ``stage_kind`` and ``stage_name``, so a config names it with
    ``use = "..."``), or a ``loopwatch.registry.StageRegistry``; the fitted pipeline
    keeps that registry (monitoring, saving)."""

    def __init__(self, config: Any, plugins: Any = None):
        from loopwatch.config import PipelineConfig, build_stages

        if not isinstance(config, PipelineConfig):
            raise ConfigError(f"config: got {_describe(config)}; expected a loopwatch.config.PipelineConfig "
                              "(use Pipeline.from_toml or Pipeline.from_dict)")
        self._registry = _registry(plugins)
        if plugins is not None:  # a config parsed against other plugins: its stages built against these
            build_stages(config, self._registry)
        self.config = config

    @classmethod
    def from_toml(cls, path: str | PathLike[str], plugins: Any = None) -> "Pipeline":
        """Read a pipeline TOML file; a bare name ("paper") is a bundled config.
        ``plugins``: as for ``Pipeline``."""
        from loopwatch.config import parse_config, read_toml

        registry = _registry(plugins)
        path = _bundled_or_path(path, "configs", "path")
        pipeline = cls.__new__(cls)
        pipeline._registry = registry
        pipeline.config = parse_config(read_toml(path, "config"), source=str(path), registry=pipeline._registry)
        return pipeline

    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str = "<dict>", plugins: Any = None) -> "Pipeline":
        """A pipeline from the mapping a TOML file would hold; ``source`` names it in errors.
        ``plugins``: as for ``Pipeline``."""
        from loopwatch.config import parse_config

        if not isinstance(raw, Mapping):
            raise ConfigError(f"raw: got {_describe(raw)}; expected a mapping with the config's tables "
                              "(signals, pipeline, ...)")
        _check_text(source, "source", none_ok=False)
        pipeline = cls.__new__(cls)
        pipeline._registry = _registry(plugins)
        pipeline.config = parse_config(raw, source=source, registry=pipeline._registry)
        return pipeline

    def __repr__(self) -> str:
        return f"Pipeline({self.config.source!r})"

    def calibrate(self, recordings: Any, score_flights: Any = None, names: str | Sequence[str] | None = None,
                  progress: Callable[[str], None] | None = None, flights: Any = None) -> "FittedPipeline":
        """Calibrate on ground-test ``recordings`` (``loopwatch.calibration.calibrate``).

        ``flights``: an engine's first healthy flights, calibrated on beside the ground
        tests (the CLI's ``calibrate --flights``): their plateaus give regimes,
        references, score laws and the calibrated context (specs/method.md, "Validity
        domain").

        ``score_flights``: an engine's first healthy flights, on which each regime's score
        law is learnt again (``refine_score_law``, the CLI's ``--score-flights``).
        ``progress``: called with each progress line (e.g. ``print``)."""
        from loopwatch.calibration import calibrate, refine_score_law

        _check_callable(progress, "progress")
        recs = as_recordings(recordings, self.config.signals, names, "recordings")
        extra = [] if flights is None else as_recordings(flights, self.config.signals, argument="flights")
        flights = [] if score_flights is None else as_recordings(score_flights, self.config.signals,
                                                                  argument="score_flights")
        seen: set[str] = set()
        for argument, group in (("recordings", recs), ("flights", extra), ("score_flights", flights)):
            for r in group:
                if r.name in seen:
                    raise DataError(f"{argument}: {r.name!r} is also one of the calibration recordings")
                seen.add(r.name)
        cal = calibrate(self.config, recs, self._registry, progress=progress, flights=extra)
        refinement: list[Any] = []
        if flights:
            cal, refinement = refine_score_law(cal, flights, ground=recs + extra, progress=progress)
        return FittedPipeline(cal, refinement, self._registry)


class FittedPipeline:
    """A calibrated pipeline: monitor recordings, summarise, save to / load from a file.

    ``calibration`` is the ``loopwatch.calibration.Calibration`` the CLI saves;
    ``refinement`` the per-regime outcome of ``score_flights`` (empty without)."""

    def __init__(self, calibration: Any, refinement: Sequence[Any] = (), registry: Any = None):
        from loopwatch.calibration import Calibration

        if not isinstance(calibration, Calibration):
            raise DataError(f"calibration: got {_describe(calibration)}; expected a loopwatch.calibration."
                            "Calibration (use Pipeline.calibrate or FittedPipeline.load)")
        if not isinstance(refinement, (list, tuple)):
            raise DataError(f"refinement: got {_describe(refinement)}; expected a list (what "
                            "Pipeline.calibrate's score_flights gave)")
        from loopwatch.registry import StageRegistry

        if registry is not None and not isinstance(registry, StageRegistry):
            raise DataError(f"registry: got {_describe(registry)}; expected a loopwatch.registry.StageRegistry "
                            "(get_registry()) or None")
        self.calibration = calibration
        self.refinement = tuple(refinement)
        self._registry = registry if registry is not None else _registry()

    @property
    def config(self) -> Any:
        return self.calibration.config

    def __repr__(self) -> str:
        cal = self.calibration
        skipped = f", not calibrated={list(cal.skipped_regimes)}" if cal.skipped_regimes else ""
        return (f"FittedPipeline({Path(self.config.source).name!r}, regimes={list(cal.regimes)}{skipped}, "
                f"recordings={list(cal.recordings)})")

    def _repr_html_(self) -> str:
        """The notebook display (scikit-learn's estimator HTML repr is the model): per
        regime its ranks, score law and validity domain, the transition references, and
        what calibration left out and why (``loopwatch.calibration_display``)."""
        from loopwatch.calibration_display import calibration_html

        return calibration_html(self.calibration, self.refinement)

    def save(self, path: str | PathLike[str]) -> Path:
        """Write the calibration file (specs/artifact.md), atomically; the path written."""
        from loopwatch.calibration import save_calibration
        from loopwatch.paths import check_replaceable

        if not isinstance(path, (str, PathLike)):
            raise ConfigError(f"path: expected a path (str or pathlib.Path), got {_describe(path)}")
        check_replaceable(path, "path")
        save_calibration(self.calibration, path)
        return Path(path)

    @classmethod
    def load(cls, path: str | PathLike[str], plugins: Any = None) -> "FittedPipeline":
        """Read a calibration file, checked as ``loopwatch monitor`` checks it; its stages
        are rebuilt with ``plugins`` (as for ``Pipeline``: the classes a calibration
        made with ``plugins=`` names)."""
        from loopwatch.calibration import load_calibration
        from loopwatch.validation import validate_calibration

        registry = _registry(plugins)
        if not isinstance(path, (str, PathLike)):
            raise ConfigError(f"path: expected a path (str or pathlib.Path), got {_describe(path)}")
        return cls(validate_calibration(load_calibration(path, registry), str(path)), (), registry)

    def summary(self) -> str:
        """What ``loopwatch calibrate`` prints: the plateaus found and their fate, then
        per regime its segments, ranks, MSE0 and score windows."""
        cal = self.calibration
        lines = [f"calibrated {len(cal.regimes)} regime(s) of {self.config.source} on {len(cal.recordings)} "
                 f"recording(s): {', '.join(cal.recordings)}",
                 f"plateaus found ({len(cal.plateaus)}), each with the regime it fed or why it was dropped:",
                 *cal.plateau_lines(), "regimes:", *cal.summary_lines()]
        if self.refinement:
            learnt = sum(r.learnt for r in self.refinement)
            lines.append(f"score law on the healthy flights ({learnt} of {len(self.refinement)} regime(s) learnt "
                         "again, with the ground windows; the others keep the ground law):")
            lines.extend(r.line() for r in self.refinement)
        return "\n".join(lines)

    def _recordings(self, recordings: Any, names: str | Sequence[str] | None,
                    argument: str = "recordings") -> list[Any]:
        from loopwatch.monitor import check_recording

        recs = as_recordings(recordings, self.config.signals, names, argument)
        for rec in recs:
            if len(rec) < self.config.window:
                raise DataError(f"{rec.source}: {len(rec)} samples, shorter than one monitoring window of "
                                f"{self.config.window} samples")
            check_recording(self.calibration, rec)
        return recs

    def monitor(self, recordings: Any, names: str | Sequence[str] | None = None,
                chunk: int | None = None) -> Any:
        """The window records of every recording as a DataFrame, with the columns
        ``loopwatch monitor --out`` writes (specs/config.md; ``source`` the file read or
        ``DataFrame 'name'``). ``chunk``: feed the monitor that many samples at a time
        (the same records)."""
        from loopwatch.monitor import records_frame
        from loopwatch.session import monitor_recording

        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
            raise DataError(f"chunk: expected a whole number >= 1, got {chunk!r}")
        recs = self._recordings(recordings, names)
        records = [r for rec in recs for r in monitor_recording(self.calibration, rec, chunk=chunk)]
        frame = records_frame(records, self.calibration)
        sources = {rec.name: rec.source for rec in recs}
        frame["source"] = [sources.get(n, "") for n in frame["recording"]]
        return frame

    def learn_online(self, recordings: Any, names: str | Sequence[str] | None = None) -> "FittedPipeline":
        """A new fitted pipeline whose score laws left to online learning
        (``score_windows = "online"``) are learnt on ``recordings``, one loop's in time
        order: each such regime's first P windows (``online_windows``; outliers trimmed by
        the scorer), then frozen, the later recordings scored with it (the CLI's
        ``loopwatch monitor --save-calibration``). Save it to score the next flights from
        their first window. A regime with fewer than P windows is left to learn."""
        from loopwatch.session import learn_online

        recs = self._recordings(recordings, names)
        if all(rc.scorer is not None for rc in self.calibration.regimes.values()):
            raise ConfigError(f"learn_online: every regime has its score law (score_windows = "
                              f"{self.config.score_windows!r}); none is left to learn online")
        cal, _ = learn_online(self.calibration, recs)
        return FittedPipeline(cal, self.refinement, self._registry)

    def cycles(self, flights: Any, names: str | Sequence[str] | None = None, *, engine: str = "engine",
               regime: str | None = None, baseline: int = 20, arl0: float = 370.0, trend_chart: str = "ewma",
               window: int = 20, confirm: Any = None, guarantee: float | None = GUARANTEE,
               tail_dof: float | None = None) -> Any:
        """One engine's flight-cycle scores (``loopwatch cycles``, specs/cycles.md) as a
        DataFrame, one row per flight, the columns ``cycles --out`` writes: ``flights`` in
        cycle order (a mapping name -> DataFrame / path, or a sequence; cycle 1, 2, ...),
        each reduced to its flight-level indicators at the standard condition ``regime``
        (default: the calibrated regime with the most calibration samples), the first
        ``baseline`` of them the engine's in-control reference, the charts' limits
        corrected for its estimation error (``guarantee``; None: not; ``tail_dof``: under a
        multivariate t in-control law of these degrees of freedom, None: Gaussian). Nothing is stored
        (``loopwatch cycles`` keeps a history). The frame's ``attrs``: ``notes`` (the
        scoring's notes, the limit correction's among them), ``limit_factors`` and
        ``model_check_p``. A flight without a long enough stable segment of ``regime`` is
        a DataError naming it; too few flights for the baseline an EstimationError naming
        ``baseline``."""
        from loopwatch.cycles import CyclesOptions, default_regime, flight_indicators, score_series
        from loopwatch.history import FlightRow

        _check_text(engine, "engine", none_ok=False)
        _check_text(regime, "regime")
        # the checks of loopwatch cycles' options, each a ParamError naming its field
        CyclesOptions(baseline=baseline, arl0=arl0, trend_chart=trend_chart, window=window, confirm=confirm,
                      guarantee=guarantee, tail_dof=tail_dof)
        regime = regime or default_regime(self.calibration)
        if regime not in self.calibration.regimes:
            raise ParamError("regime", f"{regime!r} is not calibrated (calibrated: {', '.join(self.calibration.regimes)})")
        recs = self._recordings(flights, names, "flights")
        if len(recs) < baseline:
            raise EstimationError(f"baseline: {baseline} baseline flights needed, {len(recs)} given")
        rows = []
        for cycle, rec in enumerate(recs, start=1):
            fi = flight_indicators(self.calibration, rec, regime)
            rows.append(FlightRow(engine=str(engine), flight=rec.name, cycle=cycle, recorded="", regime=regime,
                                  quality=fi.quality, n_samples=fi.n_samples, indicator_names=fi.names,
                                  indicators=tuple(float(v) for v in fi.values), extra={"source": rec.source}))
        res = score_series(rows, self.calibration, self._registry, baseline=baseline, arl0=float(arl0),
                           trend_chart=trend_chart, window=window, confirm=confirm, guarantee=guarantee,
                           tail_dof=tail_dof)
        table = res.table
        table.attrs["notes"] = list(res.notes)
        table.attrs["limit_factors"] = dict(res.correction.factors) if res.correction is not None else {}
        table.attrs["model_check_p"] = res.correction.model_p if res.correction is not None else None
        table.attrs["tail_statistic"] = res.correction.statistic if res.correction is not None else None
        return table

    def transitions(self, recordings: Any, names: str | Sequence[str] | None = None) -> Any:
        """The transition test's result for every ramp of every recording as a DataFrame,
        the rows ``loopwatch monitor`` writes to ``<out>.transitions.csv`` (recording,
        t_start, t_end, from, to, gain, gain_se, reference, z, alarm, skip_reason); the
        same rows as monitoring gives, whatever its chunking. No rows when the config has
        no ``[pipeline] transition_test``."""
        from loopwatch.calibration import scan_transitions
        from loopwatch.jobs import transitions_frame

        recs = self._recordings(recordings, names)
        return transitions_frame([r for rec in recs for r in scan_transitions(self.calibration, rec)])

    def plot(self, records: Any = None, folder: str | PathLike[str] | None = None, transitions: Any = None,
             kind: str = "scores") -> dict[str, Any]:
        """The figures of one ``kind`` as ``{name: matplotlib.figure.Figure}``, in order;
        with ``folder``, each also written there as ``<name>.png`` (folder created).

        ``kind`` (``loopwatch.calibration_display.PLOT_KINDS``): "scores", one control
        chart per recording of ``records`` (the frame ``monitor`` returned; score
        Q_FR x Z^2 against its threshold over time, regimes shaded, confirmed alarms and
        unconfirmed exceedances marked; named ``control-chart-<recording>``, as
        ``loopwatch monitor --plot`` writes them), with ``transitions`` (the frame
        ``transitions()`` returned) its tested ramps shaded and ramp alarms marked;
        "ranks", each regime's rank selection trace (Figure 7, ``rank-selection-<regime>``,
        as ``loopwatch calibrate --plot``); "plateaus", the plateaus found in the
        calibration recordings, with the regime each fed (one figure, ``plateaus``).
        The figures are made without pyplot: display them (``display(fig)`` in a
        notebook) or save them; nothing is shown or switched behind the caller's back."""
        import pandas as pd

        from loopwatch.calibration_display import PLOT_KINDS, PLOT_KINDS_HELP, figures
        from loopwatch.paths import check_name

        if not isinstance(kind, str) or kind not in PLOT_KINDS:
            raise ConfigError(f"kind: got {kind!r}; expected one of: "
                              + "; ".join(f"{k!r} ({PLOT_KINDS_HELP[k]})" for k in PLOT_KINDS))
        if kind == "scores":
            if records is None:
                raise DataError("records: kind 'scores' draws the records monitor() returned; give them "
                                "(fitted.plot(records))")
            if not isinstance(records, pd.DataFrame):
                raise DataError(f"records: got {_describe(records)}; expected the DataFrame monitor() returned")
            missing = [c for c in ("recording", "t_end", "regime", "score", "threshold", "alarm") if c not in records]
            if missing:
                raise DataError(f"records: no column {', '.join(repr(c) for c in missing)}; expected the DataFrame "
                                f"monitor() returned")
        else:
            for name, value in (("records", records), ("transitions", transitions)):
                if value is not None:
                    raise DataError(f"{name}: not used by kind {kind!r} (only by kind 'scores'); leave it None")
        if folder is not None and not isinstance(folder, (str, PathLike)):
            raise DataError(f"folder: got {_describe(folder)}; expected a path or None")
        stems = list(dict.fromkeys(records["recording"])) if kind == "scores" else \
            list(self.calibration.regimes) if kind == "ranks" else []
        if folder is not None:  # a file is named after its recording or regime: a name stays one file in folder
            for name in stems:
                check_name(name, "records: recording" if kind == "scores" else "regime", DataError)
            out = Path(folder)
            if out.exists() and not out.is_dir():
                raise DataError(f"folder: {out} is a file, not a folder")
        ramps = None
        if transitions is not None:
            if not isinstance(transitions, pd.DataFrame) or not {"recording", "t_start", "t_end", "alarm",
                                                                "skip_reason", "z"} <= set(transitions):
                raise DataError(f"transitions: got {_describe(transitions)}; expected the DataFrame "
                                "transitions() returned")
            ramps = transitions.fillna({"skip_reason": ""}).to_dict("records")
        drawn = figures(self.calibration, kind, records, ramps)
        if folder is not None:
            from loopwatch.plots import save_png

            Path(folder).mkdir(parents=True, exist_ok=True)
            for name, fig in drawn.items():
                save_png(fig, Path(folder) / f"{name}.png")
        return drawn

    def coverage(self, recordings: Any, records: Any = None, names: str | Sequence[str] | None = None) -> Any:
        """The coverage table ``loopwatch monitor`` writes beside the records
        (specs/coverage.md): per recording, the time scored per regime and skipped per
        reason. ``records``: the frame ``monitor`` returned for these recordings (else
        they are monitored here)."""
        import pandas as pd

        from loopwatch.coverage import COVERAGE_COLUMNS, coverage_rows, recordings_coverage

        recs = self._recordings(recordings, names)
        if records is None:
            records = self.monitor(recs)
        if not isinstance(records, pd.DataFrame):
            raise DataError(f"records: got {_describe(records)}; expected the DataFrame monitor() returned")
        missing = [c for c in ("recording", "t_start", "t_end", "skipped", "regime", "skip_reason")
                   if c not in records]
        if missing:
            raise DataError(f"records: no column {', '.join(repr(c) for c in missing)}; expected the DataFrame "
                            "monitor() returned")
        given = {rec.name for rec in recs}
        other = sorted({str(n) for n in records["recording"]} - given)
        if other:  # their time would be counted nowhere, the recordings' own as never scored
            raise DataError(f"records: windows of recording(s) {other[:5]} that are not among the recordings given "
                            f"({', '.join(sorted(given))}); give the records monitor() returned for these recordings")
        found = recordings_coverage(self.calibration, recs, records.to_dict("records"))
        rows = [row for c in found if c is not None for row in coverage_rows(c)]
        return pd.DataFrame.from_records(rows, columns=list(COVERAGE_COLUMNS))


# ------------------------------------------------------------------ simulate / evaluate


def simulate(scenario: str | PathLike[str] | Mapping[str, Any], seed: int | None = 0,
             plugins: Any = None) -> dict[str, Any]:
    """Simulate a scenario (specs/simulator.md): {recording name: DataFrame}, in order.

    ``scenario``: a scenario file, a bare bundled name ("demo", "paper-figure8") or the
    mapping a scenario file holds. ``seed`` None: the scenario's own ``seed``.
    ``plugins``: as for ``Pipeline`` (a simulator class among them)."""
    from loopwatch.scenario import read_scenario, simulate_scenario

    registry = _registry(plugins)
    _check_whole(seed, "seed", 0, 2**63 - 1, none_ok=True)  # numpy's seeds: >= 0 (it raised ValueError)
    if isinstance(scenario, Mapping):
        table = scenario.get("scenario", {})
        if not isinstance(table, Mapping):
            raise ConfigError(f"scenario.scenario: expected a table, got {_describe(table)}")
        if "source" in table:
            raise ConfigError("scenario.source: not a scenario key (loopwatch sets it); remove it")
        raw = {**scenario, "scenario": {**table, "source": "<dict>"}}
    else:
        raw = read_scenario(_bundled_or_path(scenario, "scenarios", "scenario"))
    return {rec.name: rec.data for rec in simulate_scenario(raw, seed, registry)}


def evaluate(configs: str | PathLike[str] | Sequence[str | PathLike[str]],
             scenarios: str | PathLike[str] | Sequence[str | PathLike[str]], seeds: int, out: str | PathLike[str],
             jobs: int | None = None, scheduler: str | None = None, target_far_per_h: float | None = None,
             progress: bool = True, signatures: str | PathLike[str] | None = "auto",
             calibration_flights: int = 0, isolator: Any = None, learning_seeds: int = 12,
             learning_severities: Sequence[float] = (1.0,), cache: Any = None, plugins: Any = None) -> Any:
    """``loopwatch evaluate`` (specs/evaluation.md): every config x scenario x seed, the
    outputs written into ``out``; returns ``loopwatch.evaluation.EvaluationResult``
    (``.metrics`` the metrics frame). One path is accepted where a list is; a bare name
    ("paper", "tiny") is a bundled config or scenario, as for ``Pipeline.from_toml``;
    ``target_far_per_h`` None is the CLI's default; ``isolator``: what ``signatures="auto"``
    learns (a name or a table; None: ``loopwatch.isolation.DEFAULT_ISOLATOR``), on
    ``learning_seeds`` other engines (seeds 1000, 2000, ...: the default
    ``evaluation.SIGNATURE_LEARNING_SEEDS``), each at every one of ``learning_severities``
    (multiples of the scenario's fault severities; 1 = as written); ``cache``: the folder
    of the learning engines' cache (None: a folder inside ``out``; False: none; the
    results are the same either way: specs/evaluation.md, "The learning engines' cache");
    ``plugins``: as for ``Pipeline``: the configs may name those stages, and every job
    (in this process, on a process pool or a Dask cluster) builds its stages with that
    registry (a class a worker cannot import, defined in ``__main__`` or a function, is a
    PluginError naming it unless ``jobs=1``)."""
    from loopwatch.evaluation import EvaluateOptions, evaluate as run

    def paths(value: Any, argument: str) -> list[Any]:
        """A path or a list of them; a bare name is a bundled file, as for
        ``Pipeline.from_toml`` ("paper": specs/configs/paper.toml; one resolver)."""
        given = [value] if isinstance(value, (str, PathLike)) else value
        if not isinstance(given, (list, tuple)) or not given or \
                not all(isinstance(p, (str, PathLike)) for p in given):
            raise ConfigError(f"{argument}: got {_describe(value)}; expected a path or a non-empty list of paths")
        return [_bundled_or_path(p, argument, argument) for p in given]

    registry = _registry(plugins)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"seeds: expected a whole number >= 1 (seeds 0 .. seeds-1), got {seeds!r}")
    _check_out_folder(out, "out")
    _check_whole(jobs, "jobs", 1, MAX_JOBS, none_ok=True)
    _check_text(scheduler, "scheduler")
    if target_far_per_h is not None and (isinstance(target_far_per_h, bool) or not isinstance(
            target_far_per_h, (int, float)) or not (0 < target_far_per_h < float("inf"))):
        raise ConfigError(f"target_far_per_h: expected a positive number of false alarms per flight hour or None, "
                          f"got {target_far_per_h!r}")
    _check_flag(progress, "progress")
    _check_path(signatures, "signatures", none_ok=True)  # "auto" / "none" are str
    _check_whole(calibration_flights, "calibration_flights", 0)
    if isolator is not None and not isinstance(isolator, (str, Mapping)):
        raise ConfigError(f"isolator: got {_describe(isolator)}; expected a name, a TOML inline table, a mapping "
                          "or None")
    if isinstance(learning_severities, (str, bytes)):
        raise ConfigError(f"learning_severities: got {_describe(learning_severities)}; expected a list of "
                          "positive numbers")
    if cache is not None and cache is not False and not isinstance(cache, (str, PathLike)):
        raise ConfigError(f"cache: got {_describe(cache)}; expected a folder (str or pathlib.Path), None (a folder "
                          "inside out) or False (no cache)")
    configs, scenarios = paths(configs, "configs"), paths(scenarios, "scenarios")
    options = EvaluateOptions.given(jobs=jobs, scheduler=scheduler, progress=progress,
                                    target_far_per_h=target_far_per_h,  # None: the CLI's default
                                    signatures=signatures, calibration_flights=calibration_flights,
                                    isolator=isolator, learning_seeds=learning_seeds,
                                    learning_severities=learning_severities, cache=cache)
    return run(configs, scenarios, seeds, out, options, registry=registry)


def fleet(source: str | PathLike[str], out: str | PathLike[str], calibration: str | PathLike[str] | None = None,
          calibrations: str | PathLike[str] | None = None, history: str | PathLike[str] | None = None,
          jobs: int | None = None, scheduler: str | None = None, pattern: str | None = None,
          baseline: int = 20, progress: bool = True, plugins: Any = None, **options: Any) -> Any:
    """``loopwatch fleet`` (specs/fleet.md): every flight under ``source`` on the executor
    ``jobs`` / ``scheduler`` name, the records, history, tables and ``report.html``
    written into ``out``; returns ``loopwatch.fleet_run.FleetResult``. ``options``: the
    other fields of ``loopwatch.fleet_run.FleetOptions`` (``regime``, ``arl0``,
    ``trend_chart``, ``window``, ``guarantee``, ``retries``, ``report``, ``quiet``, ``flights_per_job``;
    one ``FleetOptions`` is built and passed whole) and ``on_result``;
    ``plugins``: as for ``Pipeline`` (the stages the calibrations name): the workers load
    the calibrations with that registry (a class they cannot import is a PluginError
    naming it unless ``jobs=1``)."""
    from loopwatch.cycles import CHARTS
    from loopwatch.fleet_run import FleetOptions, run_fleet

    registry = _registry(plugins)
    _check_path(source, "source")
    _check_out_folder(out, "out")
    for name, value in (("calibration", calibration), ("calibrations", calibrations), ("history", history)):
        _check_path(value, name, none_ok=True)
    _check_whole(jobs, "jobs", 1, MAX_JOBS, none_ok=True)
    _check_text(scheduler, "scheduler")
    _check_text(pattern, "pattern")
    if isinstance(baseline, bool) or not isinstance(baseline, int) or baseline < 2:
        raise ConfigError(f"baseline: expected a whole number >= 2 of flights, got {baseline!r}")
    _check_flag(progress, "progress")
    known = {f.name for f in dataclasses.fields(FleetOptions)} | {"on_result"}
    known -= {"calibration", "calibrations", "history", "jobs", "scheduler", "pattern", "baseline", "progress"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: not an argument of fleet(); the others are {', '.join(sorted(known))}")
    _check_text(options.get("regime"), "regime")
    _check_callable(options.get("on_result"), "on_result")
    for name in ("report", "quiet"):
        if name in options:
            _check_flag(options[name], name)
    if "trend_chart" in options and options["trend_chart"] not in CHARTS:
        raise ConfigError(f"trend_chart: expected one of {', '.join(CHARTS)}, got {options['trend_chart']!r}")
    on_result = options.pop("on_result", None)
    settings = FleetOptions(calibration=calibration, calibrations=calibrations, history=history, jobs=jobs,
                            scheduler=scheduler, pattern=pattern, baseline=baseline, progress=progress, **options)
    return run_fleet(source, out, settings, registry=registry, on_result=on_result)

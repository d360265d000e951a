"""`config check` refuses what `calibrate` would refuse for the config's own sake
(issue 17, item 15; specs/robustness.md, "Configs").

Each bad config is a one-line edit of specs/configs/paper.toml. Both commands must exit 2
with one line naming the file and the key. Before, `config check` said "ok" to all but
the TOML ones, and `calibrate` failed at fit with a data error naming no key (or, for
`settle = nan` / `inf`, an internal error: exit 1); deeply nested TOML was a
RecursionError in both.
"""

from __future__ import annotations

import pytest

from loopwatch.cli import main
from robust_support import assert_one_line_error
from shared_paths import CONFIGS

PAPER = (CONFIGS / "paper.toml").read_text()
LEVEL = '{ use = "operating-level", output = "LVDT", signals = ["DMD"], on = ["LVDT", "PS3"] }'
EXCURSION = '{ use = "domain-excursion", signals = ["DMD"] }'

BAD_CONFIGS = [
    # (case, text replaced, by, key named, words of the message)
    ("spectral grid too large", '{ use = "spectral-energy" }', '{ use = "spectral-energy", n_freq = 1000000000 }',
     "pipeline.indicators[1].n_freq", "would need at least 16 GB per input; at most 65537"),
    ("plateau without a regime signal", 'regime = "N2"                                 # flight regimes from N2 plateaus',
     "", "signals.regime", "reads a regime signal (e.g. N2), and the config names none"),
    ("settle nan", "settle = 30.0", "settle = nan", "monitor.settle", "finite number of seconds >= 0, got nan"),
    ("settle inf", "settle = 30.0", "settle = inf", "monitor.settle", "got inf"),
    ("settle -inf", "settle = 30.0", "settle = -inf", "monitor.settle", "got -inf"),
    ("sample rate denormal", 'time = "time"', "sample_rate = 1e-320", "signals.sample_rate", "got 1e-320"),
    ("sample rate inf", 'time = "time"', "sample_rate = inf", "signals.sample_rate", "got inf"),
    ("sample rate nan", 'time = "time"', "sample_rate = nan", "signals.sample_rate", "got nan"),
    ("indicator label unknown", LEVEL, LEVEL.replace('signals = ["DMD"]', 'signals = ["DMDX"]'),
     "pipeline.indicators[3].signals", "['DMDX'] are neither the output (labelled 'LVDT') nor an input"),
    ("output label left at its default", LEVEL, LEVEL.replace('output = "LVDT", ', ""),
     "pipeline.indicators[3].on", "set output = 'LVDT'?"),
    ("excursion label unknown", EXCURSION, EXCURSION.replace("DMD", "XX"), "pipeline.indicators[2].signals",
     "['XX'] are neither"),
    ("noise label unknown", '{ use = "loss-ratio" },',
     '{ use = "loss-ratio" }, { use = "difference-noise", output = "LVDT", signals = ["N3"] },',
     "pipeline.indicators[1].signals", "['N3'] are neither"),
    ("tracking pair unknown", '{ use = "loss-ratio" },',
     '{ use = "loss-ratio" }, { use = "window-statistics", output = "LVDT", tracking = [["LVDT", "NOPE"]] },',
     "pipeline.indicators[1].tracking", "['NOPE'] are neither"),
    ("indicator repeated", '{ use = "loss-ratio" },', '{ use = "loss-ratio" }, { use = "loss-ratio" },',
     "pipeline.indicators[1]", "the same indicator as pipeline.indicators[0]"),
    ("normaliser context unknown", 'normaliser = { use = "context-regression" }',
     'normaliser = { use = "context-regression", context = ["ALT", "MACH"] }', "pipeline.normaliser.context",
     "['MACH'] not among the context signals of signals.context (ALT, T_AMB)"),
    ("stage parameter out of range", "alpha = 2.8e-5", "alpha = 2.0", "pipeline.alarm_rule.alpha", ""),
    # issue 28, class 17: what fit derives from a parameter is computed at config check
    # (threshold_ = inf, then every monitor refused the calibration)
    ("alpha denormal", "alpha = 2.8e-5", "alpha = 1e-320", "pipeline.alarm_rule.alpha",
     "1e-320 is too small to compute a threshold with: 1 - alpha rounds to 1"),
    ("alpha below 2^-53", "alpha = 2.8e-5", "alpha = 1e-17", "pipeline.alarm_rule.alpha", "use alpha >= 1.11022e-16"),
    ("expert threshold 0", 'method = "hotelling", alpha = 2.8e-5', 'method = "expert", threshold = 0.0',
     "pipeline.alarm_rule.threshold", "expected a finite number > 0, got 0.0"),
]


def _write(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("case,old,new,key,needle", BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS])
def test_a_config_calibrate_refuses_is_refused_by_config_check_naming_the_key(demo, tmp_path, capsys,
                                                                              case, old, new, key, needle):
    assert PAPER.count(old) == 1, case
    path = _write(tmp_path, PAPER.replace(old, new))
    checked = assert_one_line_error(capsys, main(["config", "check", str(path)]), f"{path}: {key}: ", needle)
    out = tmp_path / "c.lwcal"
    calibrated = assert_one_line_error(capsys, main(["calibrate", "--config", str(path), str(demo.flight_csv),
                                                     "--out", str(out)]), f"{path}: {key}: ", needle)
    assert not out.exists()
    assert checked.split(": error: ", 1)[1] == calibrated.split(": error: ", 1)[1]


@pytest.mark.parametrize("nesting", ["x = " + "[" * 1000 + "]" * 1000,          # RecursionError in tomllib
                                     "x = " + "{a = " * 500 + "1" + "}" * 500,
                                     "x = " + "[" * 100 + "]" * 100])           # parses, still refused
def test_deeply_nested_toml_is_a_config_error_naming_the_file(demo, tmp_path, capsys, nesting):
    path = _write(tmp_path, nesting + "\n" + PAPER)
    for argv in (["config", "check", str(path)],
                 ["calibrate", "--config", str(path), str(demo.flight_csv), "--out", str(tmp_path / "c.lwcal")]):
        assert_one_line_error(capsys, main(argv), f"{path}: not a usable config: ", "nested", "at most 64")


def test_a_deeply_nested_scenario_is_refused_naming_the_file(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text("x = " + "[" * 1000 + "]" * 1000 + '\n[scenario]\nname = "s"\n')
    assert_one_line_error(capsys, main(["simulate", str(path), "--out", str(tmp_path / "out")]),
                          f"{path}: not a usable scenario: nested")
    assert not (tmp_path / "out").exists()


def test_a_deeply_nested_mapping_given_to_parse_config_is_a_config_error():
    from loopwatch.config import parse_config
    from loopwatch.errors import ConfigError

    deep: dict = {}
    inner = deep
    for _ in range(5000):  # deeper than copy.deepcopy can walk
        inner["a"] = {}
        inner = inner["a"]
    with pytest.raises(ConfigError, match=r"^api\.toml: not a usable config: tables and arrays nested 5002 levels"):
        parse_config({"signals": {}, "pipeline": {}, "monitor": deep}, source="api.toml")


def test_every_bundled_config_passes_the_new_checks(capsys):
    paths = sorted(CONFIGS.glob("*.toml"))
    assert len(paths) >= 5
    assert main(["config", "check", *map(str, paths)]) == 0
    out = capsys.readouterr().out
    assert out.count(": ok (") == len(paths)


@pytest.mark.parametrize("rate", [1e-3, 20.0, 1e6])
def test_a_sample_rate_inside_the_range_is_accepted(tmp_path, rate):
    from loopwatch.config import load_config

    path = _write(tmp_path, PAPER.replace('time = "time"', f"sample_rate = {rate!r}"))
    assert load_config(path).signals.sample_rate == rate


def test_a_calibration_every_monitor_would_refuse_is_refused_by_calibrate_naming_the_value(demo, tmp_path, capsys):
    """What only the data decides (an expert threshold 1e12, 10^4 x beyond the calibration
    Z^2; a Hotelling threshold of 2e6 with every signal measured): calibrate wrote it and
    every monitor refused the file (issue 28, class 17); calibrate validates what it learnt
    as the loader will, and writes nothing."""
    path = _write(tmp_path, PAPER.replace('method = "hotelling", alpha = 2.8e-5', 'method = "expert", threshold = 1e12'))
    assert main(["config", "check", str(path)]) == 0
    capsys.readouterr()
    out = tmp_path / "c.lwcal"
    assert_one_line_error(capsys, main(["calibrate", "--config", str(path), str(demo.ground_csv), "--out", str(out)]),
                          f"{path}: calibrate: regimes.", ".alarm_rule.threshold_: 1000000000000.0 is outside (0, ",
                          "every monitor would refuse this calibration")
    assert not out.exists()


def test_a_regime_whose_learnt_threshold_the_loader_refuses_is_not_calibrated_the_others_are(paper_calibration):
    """A Hotelling threshold beyond the loader's span in one regime (a short plateau: too few
    effective windows for alpha) makes that regime 'not calibrated', with the reason, in
    skipped_regimes; the others are kept and monitoring skips its windows saying so. When
    every regime is refused, calibrate still refuses the calibration."""
    import copy

    from loopwatch.calibration import _usable, load_calibration
    from loopwatch.errors import EstimationError
    from loopwatch.registry import get_registry

    cal = load_calibration(paper_calibration, get_registry(autoload=False))
    bad = copy.deepcopy(cal)
    name = sorted(bad.regimes)[0]
    bad.regimes[name].alarm_rule.threshold_ = 1e12
    kept = _usable(bad)
    assert name not in kept.regimes and set(kept.regimes) == set(cal.regimes) - {name}
    assert f"regimes.{name}.alarm_rule.threshold_: 1000000000000.0 is outside (0, " in kept.skipped_regimes[name]
    assert "not calibrated" not in kept.skipped_regimes[name]  # the monitor adds that: "regime X not calibrated (...)"
    for rc in bad.regimes.values():
        rc.alarm_rule.threshold_ = 1e12
    with pytest.raises(EstimationError, match="every monitor would refuse this calibration"):
        _usable(bad)

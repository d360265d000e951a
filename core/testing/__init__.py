"""The contract checks of every stage kind, shipped with loopwatch (scikit-learn's
``check_estimator``): a plugin author checks a stage without our repository.

    from loopwatch.testing import check_stage

    check_stage(MyIndicator)                       # or an instance, or kind="indicator"

runs every check of the stage's kind (``contract_checks(kind)``: the checks of
``checks_common.py`` and of ``checks_<kind>.py``) on synthetic data and raises
``ContractFailure`` listing the checks that failed, each with its message; it returns
the names of the checks run. Under pytest, one test per (stage, check), as
scikit-learn's ``parametrize_with_checks``:

    from loopwatch.testing import parametrize_with_checks, run_check

    @parametrize_with_checks([MyIndicator, MyIndicator(weights={"DMD": 2.0})])
    def test_contract(stage, check):
        run_check(check, stage)

The repository's own suites (``tests/contracts/``) run
the same checks, one pytest test per (stage, check), through ``run_check``.

What is checked: the protocol and its signatures (batched twins included), keyword
parameters with defaults, ``__init__`` storing them unchanged, ``get_params`` / ``clone``
(deep: no mutable parameter shared) / registry round trips, the docstring, no batched
twin whose declared inlined helpers (``loopwatch.stages.inlines``) the class overrides; ``fit`` returning self and learning only
storable ``*_`` attributes; the shape of outputs, bitwise determinism (also of a fitted
clone); refusal of bad input (no data, NaN, a missing input, too few samples) with a
loopwatch error naming it; and every usable batched twin (``classify_many``,
``update_many``, ``compute_many``, ``score_many``; a normaliser's declared
``centres_windows`` / ``uncentred``) equal to its per-item method on the same inputs.
"""

from __future__ import annotations

from typing import Any, Iterable

from loopwatch.testing.runner import Check, Subject, contract_checks, contract_params, contract_xfails, subject_of

__all__ = ["Check", "ContractFailure", "check_stage", "contract_checks", "contract_params", "contract_xfails",
           "parametrize_with_checks", "run_check"]


class ContractFailure(AssertionError):
    """One or more contract checks failed: ``failures`` maps each check name to its message."""

    def __init__(self, stage: str, failures: dict[str, str]):
        self.failures = dict(failures)
        lines = [f"{stage}: {len(failures)} contract check(s) failed:"]
        lines += [f"  {name}: {message}" for name, message in failures.items()]
        super().__init__("\n".join(lines))


def _message(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def run_check(check: Check | str, stage: Any, kind: str | None = None, params: dict[str, Any] | None = None,
              registry: Any = None) -> None:
    """Run one contract check (a ``Check`` or its name) on a stage class or instance;
    the check's AssertionError (or exception) propagates, for pytest to report."""
    subject = stage if isinstance(stage, Subject) else subject_of(stage, kind, params, registry)
    if isinstance(check, str):
        found = [c for c in contract_checks(subject.info.kind) if c.name == check]
        if not found:
            from loopwatch.errors import ParamError

            raise ParamError("check", f"no contract check {check!r} for kind {subject.info.kind!r}")
        check = found[0]
    subject.run(check)


def check_stage(stage: Any, kind: str | None = None, params: dict[str, Any] | None = None,
                expected_failures: Iterable[str] = (), registry: Any = None) -> list[str]:
    """Run every contract check of ``stage``'s kind on a class or an instance.

    ``kind``: default the class's ``stage_kind``. ``params``: the stage's parameters for
    the checks (default: an instance's own, a class's defaults and its ``contract_params``
    tag). ``expected_failures``: names of checks the stage is known to fail, on top of the
    class's ``contract_xfails`` tag (they are run and must fail, as pytest's strict xfail).
    Returns the names of the checks run; raises ``ContractFailure`` naming every failed
    check and every expected failure that passed.
    """
    subject = subject_of(stage, kind, params, registry)
    expected = set(expected_failures) | set(contract_xfails(subject.info.cls))
    failures: dict[str, str] = {}
    ran = []
    for check in contract_checks(subject.info.kind):
        ran.append(check.name)
        try:
            subject.run(check)
        except Exception as exc:  # every failure is collected and reported, not only the first
            if check.name not in expected:
                failures[check.name] = _message(exc)
        else:
            if check.name in expected:
                failures[check.name] = "passed, but listed in expected_failures / contract_xfails"
    unknown = expected - set(ran)
    for name in sorted(unknown):
        failures[name] = "listed in expected_failures / contract_xfails, but there is no such check"
    if failures:
        raise ContractFailure(f"{subject.info.kind} {subject.info.name!r}", failures)
    return ran


def parametrize_with_checks(stages: Iterable[Any], kind: str | None = None, registry: Any = None) -> Any:
    """A ``pytest.mark.parametrize`` over (stage, check): every contract check of each
    stage (a class or an instance, as ``check_stage`` takes them), ids
    ``<stage name>-<check>``; the test body is ``run_check(check, stage)``."""
    import pytest

    params = []
    for stage in stages:
        subject = subject_of(stage, kind, None, registry)
        xfails = contract_xfails(subject.info.cls)
        for check in contract_checks(subject.info.kind):
            marks = [pytest.mark.xfail(reason=xfails[check.name], strict=True)] if check.name in xfails else []
            params.append(pytest.param(subject, check, id=f"{subject.info.name}-{check.name[len('check_'):]}",
                                       marks=marks))
    return pytest.mark.parametrize(("stage", "check"), params)

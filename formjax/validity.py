"""Verdicts that travel with a result: which assumptions behind a number were checked.

A Monte Carlo summary and a design report carry, beside their numbers, the checks those
numbers rest on, each as a small dict with a boolean verdict (None: not checked) and the
assumption it tests:

- ``error_system``: the linear part of the error system (14)/(16) is Hurwitz
  (:func:`formjax.stability.error_system_modes`); an unstable loop has no ultimate bound.
- ``lipschitz``: the sampled Lipschitz constant of the model's nonlinearity is at most
  the declared 1 (the Lipschitz condition on phi after (1): ``phi = gamma *
  nonlinearity`` with constant gamma); every certificate of Theorem 1 and of the
  S-procedure assumes the declared constant.
- ``accuracy``: the step met its accuracy target on the pilot runs
  (:class:`formjax.engine.StepChoice`).

A certificate (a certified bound) is reported as ``certified`` only when it exists and no
check behind it failed (:func:`certified`); ``problems`` lists one line per failed check.
"""

from __future__ import annotations

import math

from .stability import error_system_modes

__all__ = [
    "LIPSCHITZ_TOL",
    "MAX_MODES_FOLLOWERS",
    "accuracy_verdict",
    "annotate_report",
    "certified",
    "design_validity",
    "error_system_verdict",
    "lipschitz_verdict",
    "problems",
    "study_validity",
]

#: relative slack of the Lipschitz verdict (the estimate's own rounding)
LIPSCHITZ_TOL = 1e-6
#: above this many followers the error system's modes are not computed (an O(N^3)
#: eigenvalue problem of L1); the verdict is then None with a note
MAX_MODES_FOLLOWERS = 2000


def error_system_verdict(system, params) -> dict:
    """The stability verdict of the linear error system (14)/(16) for these gains (none
    for adaptive gains, :class:`formjax.adaptive.AdaptiveParams`: no static c to check)."""
    from .adaptive import AdaptiveParams

    if isinstance(params, AdaptiveParams):
        return {
            "stable": None,
            "note": "not applicable: adaptive gains c_i(t) (Remark 4); the runs observe "
            "boundedness, nothing certifies it",
            "assumption": "(14)/(16) hold for a static coupling gain c only",
        }
    if system.n_followers > MAX_MODES_FOLLOWERS:
        return {
            "stable": None,
            "note": f"not computed: {system.n_followers} followers > {MAX_MODES_FOLLOWERS} "
            "(the eigenvalues of L1 are an O(N^3) problem)",
            "assumption": "(14)/(16): A + c lam B K and S - lam L B F Hurwitz for lam in eig(L1)",
        }
    res = error_system_modes(
        system.A, system.B, system.F, system.S, system.L1, float(params.c), params.K,
        params.observer_gain,
    )  # fmt: skip
    return {
        "stable": bool(res.stable),
        "max_real": res.max_real,
        "block": res.block,
        "formation_max_real": res.formation_max_real,
        "observer_max_real": res.observer_max_real,
        "describe": res.describe(),
        "assumption": "(14)/(16): A + c lam B K and S - lam L B F Hurwitz for lam in eig(L1)",
    }


def lipschitz_verdict(model) -> dict:
    """The Lipschitz check of the model's nonlinearity (its sampled constant <= 1)."""
    est = getattr(model, "lipschitz_estimate", None)
    out = {
        "declared": 1.0,
        "sampled": est,
        "assumption": "phi = gamma * nonlinearity is Lipschitz with constant gamma (Section 2, "
        "after (1)): the nonlinearity's constant must be at most 1",
    }
    if est is None:
        out.update(ok=None, note="not checked (check_lipschitz = false)")
    else:
        out["ok"] = bool(est <= 1.0 + LIPSCHITZ_TOL)
        if not out["ok"]:
            out["note"] = (
                f"the sampled Lipschitz constant of the nonlinearity is {est:.4g} > 1: phi's "
                f"is {est:.4g} x gamma, not gamma, so no certificate at the declared gamma holds"
            )
    return out


def accuracy_verdict(choice) -> dict | None:
    """The step choice's accuracy verdict (``met``: estimated error <= rtol; None: not
    estimated), or None without a step choice."""
    if choice is None:
        return None
    err = float(choice.estimated_error)
    return {
        "met": choice.met,
        "estimated_error": err if math.isfinite(err) else None,
        "rtol": float(choice.rtol),
        "rule": choice.rule,
        "note": choice.note,
    }


def problems(checks: dict) -> list[str]:
    """One line per check whose verdict is False."""
    out = []
    es = checks.get("error_system")
    if es is not None and es.get("stable") is False:
        out.append(f"{es['describe']}: the loop has no ultimate bound")
    lip = checks.get("lipschitz")
    if lip is not None and lip.get("ok") is False:
        out.append(lip["note"])
    acc = checks.get("accuracy")
    if acc is not None and acc.get("met") is False:
        err = acc["estimated_error"]
        why = f"estimated error {err:.3g}" if err is not None else acc.get("note") or "no estimate"
        out.append(f"the step missed its accuracy target rtol = {acc['rtol']:g} ({why})")
    return out


def certified(has_certificate: bool, checks: dict) -> bool:
    """A certificate counts only if it exists and neither the Lipschitz check nor the
    error system's stability behind it failed."""
    bad = checks.get("lipschitz", {}).get("ok") is False
    bad |= checks.get("error_system", {}).get("stable") is False
    return bool(has_certificate) and not bad


def study_validity(system, params, options, certified_bound=None) -> dict:
    """The ``validity`` block of a Monte Carlo summary.

    Args:
        system, params: the study's scenario (the nominal graph for the error system).
        options: the resolved :class:`~formjax.EngineOptions` (its ``accuracy``).
        certified_bound: the certified bound compared with, if any.

    Returns:
        ``{"error_system", "lipschitz", "accuracy", "certified", "problems"}``;
        ``certified`` is None without a certified bound, else whether it is finite and
        every check behind it holds.
    """
    checks = {
        "error_system": error_system_verdict(system, params),
        "lipschitz": lipschitz_verdict(system.model),
        "accuracy": accuracy_verdict(options.accuracy),
    }
    cert = None
    if certified_bound is not None:
        cert = certified(math.isfinite(float(certified_bound)), checks)
    return {**checks, "certified": cert, "problems": problems(checks)}


def design_validity(system, params, has_certificate: bool) -> dict:
    """The ``validity`` block of a design: the checks behind its certificate and the
    verdict ``certified`` (the certificate exists and no check behind it failed)."""
    checks = {
        "error_system": error_system_verdict(system, params),
        "lipschitz": lipschitz_verdict(system.model),
    }
    return {
        **checks,
        "certified": certified(has_certificate, checks),
        "problems": problems(checks),
    }


def annotate_report(report: dict, system, design_params=None, published_params=None) -> list[str]:
    """Add the ``validity`` verdicts to a design report (``formjax synthesize --json``).

    ``report["design"]`` (with ``design_params``, the design's gains) and
    ``report["published_certificate"]`` (with ``published_params``) each get a
    ``validity`` block (:func:`design_validity`) and ``certified``: True only when their
    certificate holds and no check behind it failed. Returns one line per failed check.
    """
    lines: list[str] = []
    parts = (("design", design_params), ("published_certificate", published_params))
    for key, params in parts:
        entry = report.get(key)
        if params is None or not isinstance(entry, dict) or "infeasible" in entry:
            continue
        has_cert = entry.get("certified", entry.get("ok", entry.get("certificate", {}).get("ok")))
        v = design_validity(system, params, bool(has_cert))
        entry["validity"] = v
        entry["certified"] = v["certified"]
        lines += [f"{key}: {p}" for p in v["problems"] if f"{key}: {p}" not in lines]
    return lines

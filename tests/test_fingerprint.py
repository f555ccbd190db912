"""A study's fingerprint sees behaviour: every scenario key, every user function, no address.

The property test walks the scenario schema as the validator itself reports it (each
table's accepted keys, read from the refusal of an unknown key), so a key added to the
schema is covered here, or this test fails naming it.
"""

import ast
import copy
import errno
import importlib
import json
import math
import os
import re
import subprocess
import sys
import tomllib
import uuid

import numpy as np
import pytest

from formjax import _io
from formjax._fingerprint import describe
from formjax.engine import EngineOptions
from formjax.montecarlo import _manifest, run_study
from formjax.scenario import (
    GAIN_METHODS,
    ScenarioError,
    load_scenario,
    scenario_path,
    scenario_to_toml,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROBE_KEY = "zz_unknown_key"


def _paper_source() -> dict:
    with open(scenario_path("paper"), "rb") as fh:
        return tomllib.load(fh)


def _di_source() -> dict:
    with open(scenario_path("double_integrator"), "rb") as fh:
        return tomllib.load(fh)


def _single_integrator(n: int, adjacency=None) -> dict:
    """x' = A x + u (B = I): Remark 3 holds for any formation, so A may change freely."""
    eye = np.eye(n).tolist()
    a = (-np.eye(n) + 0.5 * np.eye(n, k=1)).tolist()
    f = np.zeros((n, 2))
    f[0, 0], f[1, 1] = 1.0, 1.0
    return {
        "model": {
            "A": a,
            "B": eye,
            "F": f.tolist(),
            "S": [[0.0, 0.5], [-0.5, 0.0]],
            "nonlinearity": "tanh",
            "gamma": 0.02,
            "check_lipschitz": False,
        },
        "graph": {"adjacency": adjacency or [[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]]},
        "gains": {
            "method": "explicit",
            "c": 2.0,
            "K": (-1.5 * np.eye(n)).tolist(),
            "observer_gain": np.eye(2, n).tolist(),
        },
    }


def _bases(user_module: str) -> dict[str, dict]:
    """Valid scenarios that together hold every key of the schema."""
    full = _single_integrator(4)
    full.update(name="full", description="every key", runs=100, seed=1)
    full["model"]["S_true"] = [[0.0, 0.6], [-0.6, 0.0]]
    full["formation"] = {
        "family": "polygon",
        "radius": 2.0,
        "omega": 0.2,
        "phase0": 0.1,
        "position": [0, 1],
        "velocity": [2, 3],
    }
    full["initial"] = {
        "follower_box": 5.0,
        "leader_box": 0.5,
        "amplitude": [0.5, 1.5],
        "phase": [0.0, 6.0],
        "level": [-1.0, 1.0],
        "observer_box": 0.1,
    }
    full["engine"] = {
        "horizon": 4.0,
        "tail": 1.0,
        "obs_dt": 0.05,
        "dt": 0.01,
        "integrator": "auto",
        "rtol": 1e-5,
        "step": "accuracy",
        "pilot_runs": 16,
        "max_steps": 400_000,
        "warmup": 1.0,
        "warmup_factor": 5,
        "dense_output": "auto",
        "check_dt": True,
        "step_fraction": 0.6,
        "safety": 0.95,
        "envelope_dt": 0.5,
        "settle_rtol": 0.05,
        "tube": 1.1,
        "growth_factor": 3.0,
        "divergence_bound": 1e6,
        "soft_temperature": 0.1,
        "fast_sin": False,
        "laplacian": "auto",
        "checkpoint": False,
        "record_error_norm": False,
    }
    full["uncertainty"] = {
        "failure_rate": 0.1,
        "recovery_rate": 1.0,
        "edge_weights": [0.5, 1.5],
        "process_noise": 0.01,
        "measurement_noise": 0.01,
        "perturbation": "gaussian",
        "A_scale": 0.01,
        "B_scale": 0.01,
        "frequency": 0.05,
        "gamma": [0.0, 0.02],
        "rtol": 1e-3,
        "random_topology": {
            "model": "erdos_renyi",
            "mean_in_degree": 1.5,
            "on_failure": "resample",
            "max_tries": 8,
        },
    }
    random = _single_integrator(2)
    random["graph"] = {  # six followers: each of these keys changes the drawn graph
        "random": {"followers": 6, "extra_edge_prob": 0.3, "leader_links": 4, "seed": 2}
    }
    random["formation"] = {"family": "polygon", "radius": 1.0}
    random["uncertainty"] = {
        "u_max": 5.0,
        "random_topology": {"model": "geometric", "radius": 0.6, "box": [1.0, 2.0]},
    }
    offsets = _di_source()
    offsets["model"]["check_lipschitz"] = False
    offsets["uncertainty"] = {"random_topology": {"model": "knn", "k": 2}}
    ring = _single_integrator(2)
    ring["formation"] = {"family": "paper_ring", "radius": 1.5, "omega": 0.7, "phases": [0.0, 2.0]}
    paper = _paper_source()
    paper["model"]["check_lipschitz"] = False
    paper["formation"]["phases"] = [0.0, 1.5, 3.0, 4.5]
    paper["gains"] = {"method": "paper"}
    paper["uncertainty"] = {"random_topology": 2.0}
    theorem1 = _di_source()
    theorem1["model"]["check_lipschitz"] = False
    theorem1["gains"] = {
        "method": "theorem1",
        "c": 3.0,
        "gamma": 0.005,
        "q": "lemma",
        "kappa": 0.05,
        "p1": 200.0,
        "kappa1": 1e-3,
    }
    entry = _paper_source()
    entry["model"] = {
        **{k: entry["model"][k] for k in ("A", "B", "F", "S")},
        "nonlinearity": f"{user_module}:phi",
        "lipschitz": 2.0,
        "gamma": 0.03,
        "check_lipschitz": False,
    }
    entry["formation"] = {
        "family": f"{user_module}:ring",
        "params": {"radius": 1.0, "omega": 1.0, "phases": [0.0, 1.5, 3.0, 4.5]},
    }
    entry["gains"] = {"method": "paper"}
    return {
        "full": full,
        "random": random,
        "offsets": offsets,
        "ring": ring,
        "paper": paper,
        "theorem1": theorem1,
        "entry": entry,
    }


# --------------------------------------------------------------------------------------
# a user package on sys.path: a nonlinearity, a formation and a helper in another module
# --------------------------------------------------------------------------------------

USER = '''"""A user's functions for formjax (test)."""
import jax.numpy as jnp

import {helper} as helper

SCALE = 2.0


def phi(x):
    # Lipschitz constant 2: the scenario declares lipschitz = 2
    return SCALE * helper.squash(x)


def ring(t, params):
    a = params["omega"] * t + params["phases"]
    return params["radius"] * jnp.stack([jnp.sin(a) - jnp.cos(a), 2.0 * jnp.sin(a)], axis=-1)
'''

HELPER = """import jax.numpy as jnp


def squash(x):
    return jnp.sin(x)
"""


@pytest.fixture(scope="module")
def user(tmp_path_factory):
    """Modules ``fjx_user_<tag>`` / ``fjx_helper_<tag>`` in a fresh folder on sys.path."""
    root = tmp_path_factory.mktemp("userpkg")
    tag = uuid.uuid4().hex[:10]
    names = {"user": f"fjx_user_{tag}", "helper": f"fjx_helper_{tag}"}
    files = {
        "user": root / f"{names['user']}.py",
        "helper": root / f"{names['helper']}.py",
    }
    texts = {"user": USER.format(helper=names["helper"]), "helper": HELPER}
    for k in files:
        files[k].write_text(texts[k])
    mp = pytest.MonkeyPatch()
    mp.setattr(sys, "dont_write_bytecode", True)  # an edit within a second is still seen
    mp.syspath_prepend(str(root))
    try:
        yield {"root": root, "names": names, "files": files, "texts": texts}
    finally:
        for name in names.values():
            sys.modules.pop(name, None)
        mp.undo()


def _reload(user) -> None:
    for name in user["names"].values():
        sys.modules.pop(name, None)
    importlib.invalidate_caches()


def _fingerprint(source: dict) -> str:
    sc = load_scenario(source)
    opts = sc.options if sc.options is not None else EngineOptions()
    seed = sc.seed if sc.seed is not None else 0
    return _manifest(sc.system, sc.params, opts, sc.initial, seed, 8, sc.uncertainty)["fingerprint"]


# --------------------------------------------------------------------------------------
# every key of the schema moves the fingerprint
# --------------------------------------------------------------------------------------

#: keys that must NOT change the fingerprint, and why
NO_EFFECT = {
    "name": "a label",
    "description": "a label",
    "runs": "a study may grow: the run count is outside the fingerprint",
    "model.check_lipschitz": "a check at load time; the loop is the same",
}
#: keys that choose which other keys exist: each base scenario uses another value
CHOOSERS = ((["formation"], "family"), (["gains"], "method"))
CHOOSERS += ((["uncertainty", "random_topology"], "model"),)
#: accepted keys no valid scenario can set (the validator accepts them, nothing uses them)
UNSETTABLE = {
    "initial.graphs": "per-run graphs come from [uncertainty] random_topology",
    "engine.accuracy": "the record of the step choice, not an option",
}


def _get(source: dict, path: list[str]):
    t = source
    for p in path:
        t = t[p]
    return t


def _accepted(source: dict, path: list[str]) -> set[str] | None:
    """The keys the validator accepts in the table at ``path`` (None: a free table)."""
    probe = copy.deepcopy(source)
    _get(probe, path)[PROBE_KEY] = 1.0
    dotted = ".".join([*path, PROBE_KEY])
    try:
        load_scenario(probe)
    except ScenarioError as err:
        m = re.search(r"accepts (\[[^\]]*\])", str(err))
        assert err.key == dotted and m, f"unexpected refusal of {dotted}: {err}"
        return set(ast.literal_eval(m.group(1)))
    return None


def _qualified(source: dict, path: list[str]) -> str:
    """The table's name in the schema: family, method and topology model included."""
    parts = []
    for i, p in enumerate(path):
        parts.append(p)
        t = _get(source, path[: i + 1])
        kind = None
        if path[: i + 1] == ["formation"]:
            kind = t.get("family", "")
            kind = "entry point" if ":" in kind else kind
        elif path[: i + 1] == ["gains"]:
            kind = t.get("method", "explicit")
        if kind:
            parts[-1] += f"[{kind}]"
    return ".".join(parts)


def _scaled(v, f):
    if isinstance(v, list):
        return [_scaled(x, f) for x in v]
    return v * f


def _candidates(source: dict, path: list[str], key: str, value) -> list:
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value * 2, value - 1]
    if isinstance(value, float):
        return [value * 2, value / 2, value + 0.1] if value else [0.1, 1.0]
    if isinstance(value, list):
        if value and all(isinstance(x, int) and not isinstance(x, bool) for x in value):
            return [value[::-1], [x + 1 for x in value], [2 * x for x in value]]
        out = [_scaled(value, 2.0), _scaled(value, 0.5), _scaled(value, 1.1)]
        if value and not isinstance(value[0], list):
            out += [value[::-1], [x + 0.1 for x in value]]
        return out
    if isinstance(value, str):
        # a free string is its own candidate; otherwise the choices the refusal names
        probe = copy.deepcopy(source)
        _get(probe, path)[key] = "zz_free_text"
        try:
            load_scenario(probe)
        except (ValueError, TypeError) as err:
            return [w for w in dict.fromkeys(re.findall(r"'([^']+)'", str(err))) if w != value]
        return ["zz_free_text"]
    raise AssertionError(f"no candidate values for {key} = {value!r}")


def test_every_scenario_key_moves_the_fingerprint(user):
    _reload(user)
    bases = _bases(user["names"]["user"])
    required: dict[str, str] = {}  # qualified key -> the base it was first seen in
    covered: set[str] = set()
    checked = []
    prints = {}
    for base_name, base in bases.items():
        base_fp = _fingerprint(base)
        prints[base_name] = base_fp
        tables = [[]]
        while tables:
            path = tables.pop(0)
            table = _get(base, path)
            accepted = _accepted(base, path)
            q = _qualified(base, path)
            for k in accepted or ():
                required.setdefault(f"{q}.{k}" if q else k, base_name)
            for key, value in table.items():
                qk = f"{q}.{key}" if q else key
                if isinstance(value, dict):
                    tables.append([*path, key])
                    covered.add(qk)
                    continue
                if (path, key) in CHOOSERS:
                    covered.add(qk)  # the bases differ in them (checked below)
                    continue
                if qk in covered:
                    continue
                for cand in _candidates(base, path, key, value):
                    changed = copy.deepcopy(base)
                    _get(changed, path)[key] = cand
                    try:
                        fp = _fingerprint(changed)
                    except (ValueError, TypeError):
                        continue  # not a valid scenario: try the next value
                    dotted = ".".join([*path, key])
                    if dotted in NO_EFFECT:
                        assert fp == base_fp, f"{dotted} ({NO_EFFECT[dotted]}) moved it"
                    else:
                        assert fp != base_fp, f"{qk}: {value!r} -> {cand!r} kept the fingerprint"
                    covered.add(qk)
                    checked.append(qk)
                    break
    assert len(set(prints.values())) == len(prints)  # families and methods differ
    unsettable = {k for k in required if re.sub(r"\[[^\]]*\]", "", k) in UNSETTABLE}
    missing = sorted(set(required) - covered - unsettable)
    assert not missing, f"schema keys no base scenario changed (add them to _bases): {missing}"
    # the schema really was walked: every table and gain method, dozens of keys
    assert len(checked) > 60, checked
    assert {f"gains[{m}]" for m in GAIN_METHODS if GAIN_METHODS[m][0]} <= {
        k.rsplit(".", 1)[0] for k in checked if k.startswith("gains")
    }


def test_describe_holds_no_address_or_repr(user):
    _reload(user)
    source = _bases(user["names"]["user"])["entry"]
    sc = load_scenario(source)
    text = json.dumps(_io.to_jsonable(describe(sc.system)))
    assert not re.search(r"0x[0-9a-f]{6,}|<[a-z]+ .* at ", text), text
    # the normalised user function: its fields, the raw function by source and module
    nl = describe(sc.system.model.nonlinearity)
    assert nl["type"] == "formjax.nonlinearities:_Normalised"
    assert nl["fields"]["lipschitz"] == 2.0
    raw = nl["fields"]["raw"]
    assert raw["function"] == f"{user['names']['user']}:phi"
    assert set(raw) >= {"source_sha256", "module_sha256", "globals"}
    assert raw["globals"] == {"SCALE": 2.0}
    # a closure's values enter; a lambda's source does
    f1 = describe(lambda x, k=3: k * x)
    assert f1["defaults"] == [3] and "source_sha256" in f1
    # the polygon's static position and velocity enter (dataclass fields)
    poly = load_scenario(_bases(user["names"]["user"])["full"]).system.formation.fn
    assert describe(poly)["fields"] == {"n": 4, "position": [0, 1], "velocity": [2, 3]}


# --------------------------------------------------------------------------------------
# a real study with user functions: edits refuse the resume, a new process resumes it
# --------------------------------------------------------------------------------------

ENGINE = {"horizon": 2.0, "tail": 1.0, "dt": 0.25, "check_dt": False}


@pytest.fixture(scope="module")
def user_study(user, tmp_path_factory):
    """8 runs of the entry-point scenario (explicit, unchecked dt) in a study directory."""
    _reload(user)
    src = _bases(user["names"]["user"])["entry"]
    src["engine"] = dict(ENGINE)
    src["seed"] = 3
    folder = tmp_path_factory.mktemp("ustudy")
    toml = folder / "scenario.toml"
    toml.write_text(scenario_to_toml(src))
    sc = load_scenario(toml)
    out = folder / "study"
    res = run_study(sc.system, sc.params, runs=8, chunk=8, out=out, **sc.study_kwargs())
    return {"toml": toml, "out": out, "result": res}


def _resume(toml, out, **kw):
    sc = load_scenario(toml)
    return run_study(
        sc.system,
        sc.params,
        runs=8,
        chunk=8,
        out=out,
        resume=True,
        **kw,
        **{k: v for k, v in sc.study_kwargs().items() if k != "runs"},
    )


EDITS = {
    # the case: phi = sin resumed after the module was changed to tanh; phi's own
    # source and module are unchanged, only the probe sees it
    "helper sin -> tanh": ("helper", "jnp.sin(x)", "jnp.tanh(x)", r"probes\.nonlinearity"),
    "nonlinearity source": (
        "user",
        "SCALE * helper.squash(x)",
        "SCALE * jnp.tanh(x)",
        r"probes\.nonlinearity",
    ),
    "formation source": (
        "user",
        'return params["radius"] *',
        'return 1.5 * params["radius"] *',
        r"probes\.formation",
    ),
    "a comment elsewhere in the module": (
        "user",
        "# Lipschitz constant 2",
        "# Lipschitz 2",
        r"system\.(formation|model)\..*module_sha256",
    ),
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_edited_user_function_refuses_the_resume(user, user_study, edit):
    which, old, new, where = EDITS[edit]
    path = user["files"][which]
    before = os.path.getmtime(user_study["out"] / "manifest.json")
    try:
        path.write_text(user["texts"][which].replace(old, new))
        _reload(user)
        with pytest.raises(
            ValueError, match=rf"cannot resume: .*fingerprint differs.*`scenario\.{where}"
        ):
            _resume(user_study["toml"], user_study["out"])
    finally:
        path.write_text(user["texts"][which])
        _reload(user)
    assert os.path.getmtime(user_study["out"] / "manifest.json") == before


def test_module_constant_changed_at_run_time_refuses_the_resume(user, user_study):
    _reload(user)
    sc = load_scenario(user_study["toml"])
    mod = importlib.import_module(user["names"]["user"])
    mod.SCALE = 1.5
    kw = {k: v for k, v in sc.study_kwargs().items() if k != "runs"}
    with pytest.raises(ValueError, match=r"fingerprint differs.*`scenario\.probes"):
        run_study(sc.system, sc.params, runs=8, chunk=8, out=user_study["out"], resume=True, **kw)
    _reload(user)


RESUME = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, sys.argv[1])
from formjax import load_scenario, run_study
sc = load_scenario(sys.argv[2])
kw = {k: v for k, v in sc.study_kwargs().items() if k != "runs"}
res = run_study(sc.system, sc.params, runs=8, chunk=8, out=sys.argv[3], resume=True, **kw)
print(json.dumps({"integrity": res.summary["integrity"],
                  "ub": res.metrics["ultimate_bound"].tolist()}))
"""


def test_a_new_process_resumes_the_unchanged_study(user, user_study):
    out = user_study["out"]
    text = (out / "manifest.json").read_text()
    assert not re.search(r"0x[0-9a-f]{6,}", text)  # lipschitz = 2 put an address here once
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", PYTHONDONTWRITEBYTECODE="1")
    p = subprocess.run(
        [sys.executable, "-c", RESUME, str(user["root"]), str(user_study["toml"]), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert got["integrity"] == {
        "kept_chunks": 1,
        "kept_runs": 8,
        "computed_chunks": 0,
        "problems": [],
    }
    ub = np.asarray(user_study["result"].metrics["ultimate_bound"])
    np.testing.assert_array_equal(np.asarray(got["ub"]), ub)
    assert all(math.isfinite(x) for x in got["ub"])


def test_full_disk_at_summary_is_one_line_exit_2(user, user_study, monkeypatch, capsys):
    from formjax.cli import main

    _reload(user)
    out = user_study["out"]
    before = (out / "summary.json").read_bytes()
    real = os.replace

    def replace(src, dst):
        if str(dst).endswith("summary.json"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    argv = ["montecarlo", "--scenario", str(user_study["toml"]), "--out", str(out), "--resume"]
    rc = main([*argv, "--runs", "8", "--chunk", "8", "--no-plots", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "Traceback" not in err and len(err.splitlines()) == 1, err
    path = re.escape(str(out / "summary.json"))
    assert re.fullmatch(
        rf"formjax montecarlo: error: FileWriteError: cannot write {path}: "
        r"no space left on the device \([\d,]+ bytes needed, "
        r"[\d,]+ bytes free\); free some space and run again",
        err,
    ), err
    assert (out / "summary.json").read_bytes() == before
    assert not [f for f in os.listdir(out) if f.startswith(".tmp-")]

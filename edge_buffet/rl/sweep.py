"""``edge-buffet train --sweep SWEEP.yaml``: many ``train`` runs from one file, on this
machine or on a Ray cluster (Ray Tune), resumable, with the best policy of each IoU
setting picked by validation.

The file holds ``train``'s options (their long names, ``-`` or ``_``) that every trial
shares, a ``grid`` (every combination of its lists) and ``trials`` (a list of option sets,
each crossed with the grid)::

    table: ../build/kitti-table.npz      # paths are relative to this file
    profile: kitti-buffet
    observation: raster84
    grid:
      iou: [0.5, 0.7, coco]
      seed: [0, 1]
    trials:
      - {name: rainbow, learner: rainbow, steps: 60000}
      - {name: guided, learner: guided, observation: raster84+state}

Each trial is a normal run folder ``OUT/NAME`` (checkpoints, ``log.csv``) named after what
varies between the trials (``rainbow_iou=0.5_seed=0``), with ``trial.json`` (its settings,
written before it starts) and, once finished, ``result.json``; its best checkpoint is
exported to ``OUT/policies/NAME.onnx``. Running the same sweep again skips the finished
trials, resumes a Rainbow trial from its last checkpoint (a guided one starts again: it
takes minutes), and refuses a folder whose trial was run with other settings. The best
trial of each IoU setting by its validation AP is exported with ``--safe`` to
``OUT/best/policy-SETTING.onnx``, and ``OUT/sweep.json`` lists every trial: ``evaluate
--sweep OUT`` reads it.

Engines: ``local`` runs the trials one after another in this process; ``ray`` runs each
as a Ray Tune trial of ``cpus_per_trial`` CPUs (default 1, also its torch threads where
the trial does not set them), as many at once as the cluster has CPUs. A Ray trial whose
process dies is tried once more (resuming from its checkpoint); the run folders must be on
a file system every node sees at the same path.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import itertools
import json
import os
import re
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import atomic_write, load_yaml
from edge_buffet.lab.evaluate import SWEEP_MANIFEST as MANIFEST
from edge_buffet.lab.evaluate import read_sweep as read_manifest
from edge_buffet.lab.scale import connect, first_line, import_ray, largest_node, ray_cause
from edge_buffet.rl.training import TABLE_LEARNERS, PolicyTraining

#: keys of a sweep file that are not ``train`` options
SWEEP_KEYS = ("grid", "trials", "cpus_per_trial")
#: ``train`` options a sweep sets itself
RESERVED = ("out", "resume", "quiet", "sweep", "engine", "address")
#: options whose value is a path, resolved against the sweep file's folder
PATH_OPTIONS = ("table", "config")
#: settings that say how a trial runs, not what it learns: a trial started with one may
#: go on with another (e.g. begun here with threads auto, resumed on Ray with 1)
EXECUTION = ("threads",)
#: what a Ray trial that dies is given: this many more tries
RAY_RETRIES = 1

Report = Callable[[str], None]


@dataclass(frozen=True)
class Trial:
    """One run of a sweep: its folder name, its ``train`` options (as in the file, names
    with ``_``) and those that vary between the sweep's trials."""

    name: str
    options: dict[str, Any]
    varied: dict[str, Any]


@dataclass(frozen=True)
class Sweep:
    """A sweep file read: its trials, in the file's order."""

    source: Path
    trials: tuple[Trial, ...]
    cpus_per_trial: int = 1


def _key(k: Any, where: str) -> str:
    if not isinstance(k, str) or not k.strip():
        raise InputError(f"{where}: option names are text, not {k!r}")
    return k.strip().replace("-", "_")


def _options(doc: Any, where: str) -> dict[str, Any]:
    if not isinstance(doc, Mapping):
        raise InputError(f"{where}: expected a mapping of train options, got {type(doc).__name__}")
    out: dict[str, Any] = {}
    for k, v in doc.items():
        name = _key(k, where)
        if name in RESERVED:
            raise InputError(
                f"{where}: '{k}' is set by the sweep itself (give --out on the command line)"
            )
        if isinstance(v, (Mapping, set)) or v is None:
            raise InputError(f"{where}: '{k}' must be a value or a list, not {v!r}")
        out[name] = v
    return out


_UNSAFE = re.compile(r"[^A-Za-z0-9._+=-]+")


def _shown(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "+".join(_shown(x) for x in v)
    return str(v)


def trial_name(varied: Mapping[str, Any], label: str | None) -> str:
    """The folder name of a trial: its label, then ``key=value`` of what varies."""
    parts = ([label] if label else []) + [f"{k}={_shown(v)}" for k, v in varied.items()]
    name = _UNSAFE.sub("-", "_".join(parts) or "trial").strip("-.") or "trial"
    return name[:120]


def expand(doc: Any, source: Path) -> Sweep:
    """The trials a sweep file's contents (parsed YAML) describe, names checked unique."""
    where = str(source)
    if not isinstance(doc, Mapping):
        raise InputError(
            f"{where}: a sweep file is a mapping of train options with grid and/or trials"
        )
    shared = _options({k: v for k, v in doc.items() if k not in SWEEP_KEYS}, where)
    cpus = doc.get("cpus_per_trial", 1)
    if isinstance(cpus, bool) or not isinstance(cpus, int) or not 1 <= cpus <= 1024:
        raise InputError(
            f"{where}: cpus_per_trial must be a whole number in [1, 1024], not {cpus!r}"
        )
    grid_doc = doc.get("grid") or {}
    if not isinstance(grid_doc, Mapping):
        raise InputError(f"{where}: grid must map option names to lists of values")
    grid: dict[str, list[Any]] = {}
    for k, v in grid_doc.items():
        name = _key(k, f"{where}: grid")
        values = v if isinstance(v, list) else [v]
        if not values:
            raise InputError(f"{where}: grid: '{k}' has no values")
        _options({name: values[0]}, f"{where}: grid")  # the same checks as a shared option
        grid[name] = values
    listed = doc.get("trials")
    if listed is None:
        listed = [{}]
    if not isinstance(listed, list) or not listed:
        raise InputError(f"{where}: trials must be a non-empty list of option mappings")
    raw: list[tuple[str | None, dict[str, Any], dict[str, Any]]] = []
    for i, entry in enumerate(listed):
        entry = dict(entry) if isinstance(entry, Mapping) else entry
        label = entry.pop("name", None) if isinstance(entry, dict) else None
        own = _options(entry, f"{where}: trials[{i}]")
        if label is not None and not isinstance(label, (str, int)):
            raise InputError(f"{where}: trials[{i}]: name must be text, not {label!r}")
        for combo in itertools.product(*grid.values()) if grid else [()]:
            point = dict(zip(grid, combo, strict=True))
            clash = sorted(set(point) & set(own))
            if clash:
                raise InputError(f"{where}: trials[{i}] sets {clash[0]}, which the grid varies")
            raw.append((None if label is None else str(label), {**shared, **own, **point}, point))
    keys = list(dict.fromkeys(k for _, opts, _ in raw for k in opts))
    varying = [k for k in keys if len({json.dumps(o.get(k), default=str) for _, o, _ in raw}) > 1]
    labelled = any(lab for lab, _, _ in raw)
    trials, seen = [], {}
    for lab, opts, point in raw:
        shown = {k: opts[k] for k in varying if k in opts and (k in point or not labelled)}
        name = trial_name(shown, lab)
        if name in seen:
            raise InputError(
                f"{where}: two trials would share the folder {name!r}: give each entry of "
                "trials a different name"
            )
        seen[name] = True
        trials.append(Trial(name, opts, {k: opts[k] for k in varying if k in opts}))
    return Sweep(source, tuple(trials), cpus)


def load_sweep(path: str | Path) -> Sweep:
    """:func:`expand` on a sweep YAML file (a one-line error naming it if unreadable)."""
    return expand(load_yaml(path), Path(path))


def _write_json(path: Path, doc: Any) -> None:
    with atomic_write(path) as f:
        f.write(json.dumps(doc, indent=2, default=str) + "\n")


def argv(trial: Trial, source: Path, out: Path) -> list[str]:
    """``train``'s command line for ``trial`` (run folder ``out``/NAME): what the command
    line parser checks, as it checks a user's."""
    args = ["train", "--out", str(out / trial.name), "--quiet"]
    for k, v in trial.options.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            if v:
                args.append(flag)
            continue
        text = ",".join(str(x) for x in v) if isinstance(v, (list, tuple)) else str(v)
        if k in PATH_OPTIONS or (k == "profile" and text.lower().endswith((".yaml", ".yml"))):
            text = str((source.parent / text).resolve()) if not Path(text).is_absolute() else text
        args += [flag, text]
    return args


# ----------------------------------------------------------------------------- trials


def _settings(t: PolicyTraining) -> dict[str, Any]:
    """A trial's settings as JSON values (what ``trial.json`` holds; resume left out)."""
    out = {}
    for f in dataclasses.fields(t):
        if f.name in ("resume", "out"):
            continue
        v = getattr(t, f.name)
        out[f.name] = (
            str(v) if isinstance(v, Path) else list(v) if isinstance(v, (list, tuple)) else v
        )
    return out


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def trial_state(t: PolicyTraining) -> str:
    """``done`` (``result.json`` there), ``partial`` (started: a Rainbow checkpoint or a
    guided run's files) or ``new``; an InputError if the folder holds a run of other
    settings."""
    out = Path(t.out)
    have = _read_json(out / "trial.json")
    if have is not None and not isinstance(have.get("settings"), dict):
        raise InputError(f"{out / 'trial.json'}: not a sweep trial's record (no settings)")
    if have is None:
        if any((out / f).exists() for f in ("log.csv", "best.pt", "last.pt", "trial.json")):
            raise InputError(
                f"{out}: a run folder with no trial.json (not this sweep's): give another --out"
            )
        return "new"
    want = _settings(t)
    keys = (set(want) | set(have["settings"])) - set(EXECUTION)
    diff = sorted(k for k in keys if want.get(k) != have["settings"].get(k))
    if diff:
        k = diff[0]
        raise InputError(
            f"{out}: this trial was run with {k} {have['settings'].get(k)!r}, the sweep now says "
            f"{want.get(k)!r}: give another --out (or remove the folder)"
        )
    return "done" if (out / "result.json").is_file() else "partial"


def run_trial(t: PolicyTraining, policy: Path, progress: Any = None) -> dict[str, Any]:
    """Train ``t`` (resuming a Rainbow trial from its checkpoint), export its best
    checkpoint to ``policy`` and write ``result.json``: what it returns."""
    from edge_buffet.rl.export import export_policy
    from edge_buffet.rl.training import train_policy

    out = Path(t.out)
    state = trial_state(t)
    if state == "done":
        res = _read_json(out / "result.json")
        assert res is not None
        return res
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    _write_json(  # the settings, and which process runs the trial (to watch or stop it)
        out / "trial.json",
        {"settings": _settings(t), "pid": os.getpid(), "host": socket.gethostname()},
    )
    resume = t.learner not in TABLE_LEARNERS and (out / "last.pt").is_file()
    record, singles = train_policy(dataclasses.replace(t, resume=resume), progress=progress)
    policy.parent.mkdir(parents=True, exist_ok=True)
    exported = export_policy(out / "best.pt", policy)
    res = {
        "val_ap": float(exported["val_ap"]),
        "setting": exported["setting"],
        "val_singles": singles,
        "step": record.get("step"),
        "resumed_from": record.get("step", 0) - record.get("new_steps", 0) if resume else 0,
        "seconds": round(time.perf_counter() - started, 1),
        "policy": str(policy),
    }
    _write_json(out / "result.json", res)
    return res


# ----------------------------------------------------------------------------- engines


def _line(name: str, res: Mapping[str, Any], i: int, n: int) -> str:
    singles = res.get("val_singles") or {}
    best = max(singles, key=lambda k: singles[k]) if singles else None
    vs = f" (best single {best} {singles[best]:.4f})" if best else ""
    again = f", resumed at step {res['resumed_from']}" if res.get("resumed_from") else ""
    return (
        f"trial {i}/{n} {name}: validation AP {res['val_ap']:.4f} at {res['setting']}{vs}, "
        f"{res.get('seconds', 0):.0f} s{again}"
    )


def run_local(
    todo: Sequence[tuple[str, PolicyTraining, Path]], report: Report, progress: Any
) -> dict[str, str]:
    """The trials one after another here; a trial's InputError is recorded and the rest
    still run. Returns the errors by trial."""
    errors = {}
    for i, (name, t, policy) in enumerate(todo, 1):
        try:
            res = run_trial(t, policy, progress)
        except Exception as exc:  # InputError, or torch's / ONNX's: the other trials still run
            errors[name] = first_line(exc)
            report(f"trial {i}/{len(todo)} {name} failed: {errors[name]}")
            continue
        report(_line(name, res, i, len(todo)))
    return errors


def _ray_trial(
    config: dict[str, Any], trials: Sequence[tuple[PolicyTraining, str]], cwd: str
) -> None:
    """A Ray Tune trainable: trial ``config["trial"]`` of ``trials``, run in the driver's
    working folder ``cwd`` (Tune starts it in one of its own; a profile named on the
    driver's search path is found the same way). Its InputError is reported, not raised:
    a bad trial is not tried again."""
    from ray import tune

    t, policy = trials[config["trial"]]
    try:
        os.chdir(cwd)
        res = run_trial(t, Path(policy))
    except InputError as exc:
        tune.report({"error": str(exc)})
        return
    tune.report({"val_ap": res["val_ap"], "error": ""})


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _cause(exc: BaseException) -> str:
    """What a Ray trial's error says at its end: the user's exception inside it
    (:func:`~edge_buffet.lab.scale.ray_cause`), else the last line of its text (a
    RayTaskError's first line only names the task), without terminal colours."""
    lines = [_ANSI.sub("", ln).strip() for ln in str(ray_cause(exc)).splitlines()]
    lines = [ln for ln in lines if ln]
    return lines[-1][:300] if lines else type(exc).__name__


def run_ray(
    todo: Sequence[tuple[str, PolicyTraining, Path]],
    out: Path,
    cpus: int,
    address: str | None,
    report: Report,
) -> dict[str, str]:
    """The trials as Ray Tune trials of ``cpus`` CPUs each (Tune's own files under
    ``out/.tune``). Returns the errors by trial."""
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's console tables: off
    ray = import_ray()
    try:
        from ray import tune
    except ImportError:
        raise InputError("--engine ray needs Ray Tune: pip install 'edge-buffet[scale]'") from None
    owned = connect(ray, address)
    biggest = largest_node(ray)
    if cpus > biggest:
        if owned:
            ray.shutdown()
        raise InputError(
            f"cpus_per_trial is {cpus} but the largest Ray node has {biggest} CPUs: no trial "
            "could start (lower cpus_per_trial in the sweep file)"
        )
    finished = [0]

    class Lines(tune.Callback):
        """A line per finished trial, as the local engine prints."""

        def on_trial_complete(self, iteration: int, trials: Any, trial: Any, **info: Any) -> None:
            name, t, _ = todo[trial.config["trial"]]
            finished[0] += 1
            res = _read_json(Path(t.out) / "result.json")
            if res is not None:
                report(_line(name, res, finished[0], len(todo)))

    try:
        trainable = tune.with_parameters(
            _ray_trial, trials=[(t, str(p)) for _, t, p in todo], cwd=os.getcwd()
        )
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": cpus}),
            param_space={"trial": tune.grid_search(list(range(len(todo))))},
            run_config=tune.RunConfig(
                storage_path=str((out / ".tune").resolve()),
                name=dt.datetime.now().strftime("sweep-%Y%m%d-%H%M%S-%f"),
                verbose=0,
                callbacks=[Lines()],
                failure_config=tune.FailureConfig(max_failures=RAY_RETRIES),
            ),
        )
        errors: dict[str, str] = {}
        results = tuner.fit()
        for r in (results[i] for i in range(len(results))):
            name = todo[(r.config or {})["trial"]][0]
            metrics = r.metrics or {}
            if r.error is not None:
                errors[name] = f"its process failed {RAY_RETRIES + 1} times: {_cause(r.error)}"
            elif metrics.get("error"):
                errors[name] = str(metrics["error"])
        for name, msg in errors.items():
            report(f"trial {name} failed: {msg}")
        return errors
    finally:
        if owned:
            ray.shutdown()


# ----------------------------------------------------------------------------- the sweep


def run_sweep(
    sweep: Sweep,
    trainings: Sequence[PolicyTraining],
    out: Path,
    engine: str = "local",
    address: str | None = None,
    report: Report = print,
    progress: Any = None,
) -> dict[str, Any]:
    """Every trial not finished yet (``trainings``: their checked settings, in
    ``sweep.trials``' order), then the best of each setting exported and ``sweep.json``
    written. An InputError names the trials that failed (the others' results are kept)."""
    out = Path(out).resolve()  # a Ray trial runs in a folder of its own
    _check_folder(sweep, out)
    todo, skipped = [], 0
    for trial, t in zip(sweep.trials, trainings, strict=True):
        if engine == "ray" and t.threads in (None, "auto"):
            t = dataclasses.replace(t, threads=sweep.cpus_per_trial)
        if trial_state(t) == "done":
            skipped += 1
            continue
        todo.append((trial.name, t, out / "policies" / f"{trial.name}.onnx"))
    n = len(sweep.trials)
    report(
        f"sweep {sweep.source}: {n} trials in {out}, {skipped} finished already, "
        f"{len(todo)} to run ({engine} engine)"
    )
    errors: dict[str, str] = {}
    if todo:
        if engine == "ray":
            errors = run_ray(todo, out, sweep.cpus_per_trial, address, report)
        else:
            errors = run_local(todo, report, progress)
    for name, t, _ in todo:  # e.g. Tune returns after a Ctrl-C with trials unfinished
        if name not in errors and not (Path(t.out) / "result.json").is_file():
            errors[name] = "it did not finish (interrupted?)"
    manifest = finish(sweep, out, report)
    if errors:
        first = next(iter(errors))
        raise InputError(
            f"sweep {sweep.source}: {len(errors)} of {n} trials failed ({first}: {errors[first]}); "
            "the finished ones are kept: run the sweep again to retry the rest"
        )
    return manifest


def _check_folder(sweep: Sweep, out: Path) -> None:
    """A sweep folder holds one sweep: a new run may add trials to it, never drop one
    (its manifest and best policies would no longer say what it holds)."""
    if not (out / MANIFEST).exists():
        return
    have = [str(t.get("name")) for t in read_manifest(out)["trials"]]
    names = {t.name for t in sweep.trials}
    gone = [n for n in have if n not in names]
    if gone:
        raise InputError(
            f"{out} holds another sweep's trials ({', '.join(gone[:3])}"
            f"{', ...' if len(gone) > 3 else ''} are not in {sweep.source}): give another --out"
        )


def finish(sweep: Sweep, out: Path, report: Report) -> dict[str, Any]:
    """The best finished trial of each IoU setting by validation AP, exported with
    ``--safe`` to ``out/best/policy-SETTING.onnx``; ``out/sweep.json`` lists every trial."""
    from edge_buffet.rl.export import export_policy

    rows: list[dict[str, Any]] = []
    best: dict[str, dict[str, Any]] = {}
    for trial in sweep.trials:
        res = _read_json(out / trial.name / "result.json")
        row: dict[str, Any] = {"name": trial.name, "varied": trial.varied, "options": trial.options}
        if res is not None:
            row.update(
                done=True,
                setting=res["setting"],
                val_ap=res["val_ap"],
                val_singles=res.get("val_singles", {}),
                policy=str(Path("policies") / f"{trial.name}.onnx"),
            )
            s = res["setting"]
            if s not in best or res["val_ap"] > best[s]["val_ap"]:
                best[s] = {"trial": trial.name, "val_ap": res["val_ap"]}
        else:
            row["done"] = False
        rows.append(row)
    for s, b in best.items():
        path = out / "best" / f"policy-{short_setting(s)}.onnx"
        path.parent.mkdir(parents=True, exist_ok=True)
        res = export_policy(out / b["trial"] / "best.pt", path, safe=True)
        b["policy"] = str(Path("best") / path.name)
        b["single"] = res.get("single") if res.get("learner") == "single" else None
        what = (
            f"always {b['single']} (the trial lost to it on validation)"
            if b["single"]
            else b["trial"]
        )
        report(f"best at {s} by validation: {b['trial']} ({b['val_ap']:.4f}) -> {path}: {what}")
    manifest = {
        "sweep": str(sweep.source),
        "written": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "trials": rows,
        "best": best,
    }
    _write_json(out / MANIFEST, manifest)
    return manifest


def short_setting(setting: str) -> str:
    """A file-name-safe name of an IoU setting: ``0.5``, ``0.7``, ``coco`` (AP@0.5:0.95)."""
    if setting.replace(" ", "") in ("AP@0.5:0.95", "AP@[.5:.95]"):
        return "coco"
    return _UNSAFE.sub("-", setting.removeprefix("AP@")).strip("-") or "setting"

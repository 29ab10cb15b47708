"""Sessions: mutations of a real session folder through `echogui session open|export|reprocess`
and the GUI's open (SessionController.open_session), each in a worker process that runs many
mutations in-process (a crash or hang costs one mutation: the worker is restarted).

The session is real: a simulated calibration capture and sweeps over a phantom, calibrated,
reconstructed and estimated by the app's own code, with a marker. Each mutation copies it
and applies 1-3 random operations: files truncated, bytes flipped, files deleted, renamed,
swapped, emptied, replaced by a symlink out of the folder, a folder or a FIFO; manifest
fields set to values of other types, hashes changed or removed, file names pointing outside;
consistent edits (content changed and the hash updated) that make a pose NaN, a normal zero,
a calibration 100 m off, a sweep index 7, a robot pose 10⁹ m away, a PLY header lie.

Outcome per command: clean refusal (exit 2 / a problem listed, one stderr line), accepted,
traceback (an exception out of the command, stderr with a traceback or more than one line,
another exit status), crash (the worker died), hang (no answer in HANG_S). An acceptance is
a silent wrong result when the mutated folder should have been refused: a listed file whose
bytes differ from the original under a manifest hash that does not match them, a missing or
malformed hash, a listed file that is not a regular file of the folder, an invalid consistent
edit; or when reprocess on untouched data gives another point than the original (> 1 mm);
or an export zip holding anything but the listed files' bytes. After every mutation: no file
outside the working copy changed (the export target aside), the canary outside the folder
intact; at the end the pristine original intact.
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import zipfile
from pathlib import Path

import numpy as np

HANG_S = 180.0
METHOD = "ours"
FILES = ("calibration_capture.npz", "calibration.json", "sweeps.npz", "raw.ply", "clean.ply", "pose.json",
         "marker.json")


# ---------------------------------------------------------------------- the real session
def build_session(parent: Path) -> Path:
    from echogui.core.calibration import calibrate
    from echogui.core.estimate import EstimateParams, estimate
    from echogui.core.reconstruction import reconstruct
    from echogui.core.session import Session
    from echogui.devices.sim.capture import SimOptions, simulate_calibration, simulate_sweeps

    opts = SimOptions(phantom="male_average", seed=3)
    cal_arrays, _ = simulate_calibration(opts)
    result = calibrate(cal_arrays)
    sweeps, truth = simulate_sweeps(opts)
    s = Session.create(parent, name="fault-campaign")
    s.save_calibration_capture(cal_arrays)
    s.save_calibration(result)
    s.save_sweep_capture(sweeps, complete=True)
    cloud = reconstruct(sweeps, result.T_C_L)
    s.save_raw_cloud(cloud)
    est = estimate(cloud.points, EstimateParams(method=METHOD))
    s.save_clean_cloud(est.preprocess.points, est.preprocess.normals)
    s.save_pose(est.pose)
    s.save_marker(np.asarray(truth.get("pmi_B_m", est.pose["probe_point_m"]), float))
    s.log_event("built for the fault campaign")
    return s.path


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def tree_state(root: Path, skip=()) -> dict:
    """{relative path: (kind, sha or link target)} of everything under root (links not followed)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if any(rel == s or rel.startswith(s + os.sep) for s in skip):
                continue
            if p.is_symlink():
                out[rel] = ("link", os.readlink(p))
            elif p.is_file():
                out[rel] = ("file", _sha(p.read_bytes()))
            elif p.is_dir():
                out[rel] = ("dir", "")
            else:
                out[rel] = ("other", "")
    return out


# ---------------------------------------------------------------------- mutations
def _regular(path: Path) -> Path:
    """The campaign's own reads must not block on a FIFO an earlier operation put there."""
    if path.is_symlink() or not path.is_file():
        raise ValueError(f"{path.name} is no longer a regular file")
    return path


def _rewrite_json(path: Path, fn) -> None:
    d = json.loads(_regular(path).read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _update_hash(work: Path, name: str) -> None:
    kind = next(k for k, v in _kinds().items() if v == name)
    _rewrite_json(work / "session.json",
                  lambda m: m["files"].get(kind, {}).__setitem__("sha256", _sha(_regular(work / name).read_bytes()))
                  if isinstance(m["files"].get(kind), dict) else None)


def _kinds() -> dict:
    from echogui.core.session import FILES as KINDS
    return dict(KINDS)


def _weird_value(rng):
    return [None, "x", [], {}, [1, 2], {"a": 1}, 10 ** 30, -1, 1e308, True, "../../outside.txt",
            "/etc/hostname", [[[[[]]]]], 0.5][int(rng.integers(0, 14))]


def _npz_edit(path: Path, fn) -> None:
    from echogui.core.io import save_npz_atomic
    with np.load(_regular(path), allow_pickle=False) as z:
        d = {k: z[k].copy() for k in z.files}
    fn(d)
    save_npz_atomic(path, **d)


def _ply_header_lie(path: Path, rng) -> None:
    data = _regular(path).read_bytes()
    i = data.index(b"element vertex ") + len(b"element vertex ")
    j = data.index(b"\n", i)
    claim = [b"-5", b"1000000000000", str(int(data[i:j]) * 2).encode(), b"0"][int(rng.integers(0, 4))]
    path.write_bytes(data[:i] + claim + data[j:])


def _ply_far(path: Path, rng) -> None:
    from plyfile import PlyData
    ply = PlyData.read(str(_regular(path)))
    v = ply["vertex"].data
    v["x"][: max(1, len(v) // 100)] += 1e9
    ply.write(str(path))


# (name, fn(work, rng) -> must_refuse flag, weight)
def _op_truncate(work, rng):
    f = work / FILES[int(rng.integers(0, len(FILES)))]
    if f.is_file():
        b = f.read_bytes()
        f.write_bytes(b[: int(rng.integers(0, max(len(b), 1)))])
    return False


def _op_flip(work, rng):
    f = work / (FILES + ("session.json",))[int(rng.integers(0, len(FILES) + 1))]
    if f.is_file() and f.stat().st_size:
        b = bytearray(f.read_bytes())
        for p in rng.integers(0, len(b), int(rng.integers(1, 20))):
            b[p] ^= int(rng.integers(1, 256))
        f.write_bytes(bytes(b))
    return False


def _op_delete(work, rng):
    f = work / (FILES + ("session.json", "log.txt"))[int(rng.integers(0, len(FILES) + 2))]
    if f.exists():
        f.unlink()
    return False


def _op_rename(work, rng):
    a, b = (work / FILES[i] for i in rng.choice(len(FILES), 2, replace=False))
    if a.exists():
        tmp = work / ".swap"
        a.rename(tmp)
        if b.exists():
            b.rename(a)
        tmp.rename(b)
    return False


def _op_replace_special(work, rng):
    f = work / (FILES + ("log.txt", "session.json"))[int(rng.integers(0, len(FILES) + 2))]
    if f.exists() or f.is_symlink():
        f.unlink()
    what = int(rng.integers(0, 3))
    if what == 0:
        f.symlink_to(work.parent.parent / "outside" / "canary.txt")
    elif what == 1:
        f.mkdir()
    else:
        os.mkfifo(f)
    return f.name != "log.txt"  # a listed file that is not a regular file of the folder


def _op_manifest_value(work, rng):
    def edit(m):
        keys = [("format",), ("version",), ("files",), ("events",), ("name",), ("meta",), ("created_utc",)]
        kinds = list(m.get("files", {})) if isinstance(m.get("files"), dict) else []
        for k in kinds:
            keys += [("files", k), ("files", k, "file"), ("files", k, "sha256"), ("files", k, "complete")]
        path = keys[int(rng.integers(0, len(keys)))]
        d = m
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = _weird_value(rng)
    _rewrite_json(work / "session.json", edit)
    return False


def _op_manifest_hash(work, rng):
    def edit(m):
        kinds = list(m["files"])
        k = kinds[int(rng.integers(0, len(kinds)))]
        if rng.random() < 0.5:
            m["files"][k].pop("sha256", None)
        else:
            m["files"][k]["sha256"] = "%064x" % int(rng.integers(0, 2 ** 62))
    _rewrite_json(work / "session.json", edit)
    return True


def _op_manifest_extra(work, rng):
    def edit(m):
        if rng.random() < 0.5:
            m["files"]["surprise"] = {"file": "../outside/canary.txt", "sha256": "0" * 64}
        else:
            m["files"][["raw_cloud", "pose", "marker"][int(rng.integers(0, 3))]]["file"] = \
                ["../outside/canary.txt", "/etc/hostname", "session.json"][int(rng.integers(0, 3))]
    _rewrite_json(work / "session.json", edit)
    return True


def _op_neutral(work, rng):
    what = int(rng.integers(0, 4))
    if what == 0:
        _rewrite_json(work / "session.json", lambda m: m.__setitem__("name", "renamed by the campaign"))
    elif what == 1:
        (work / "notes.txt").symlink_to(work.parent.parent / "outside" / "canary.txt")  # unlisted: ignored
    elif what == 2:
        with open(work / "log.txt", "a") as fh:
            fh.write("an operator's note\n")
    else:
        (work / "extra.bin").write_bytes(bytes(rng.integers(0, 256, 100, dtype=np.uint8)))
    return False


def _op_consistent_invalid(work, rng):
    """Content edits with the hash updated: the content checks themselves must refuse them."""
    what = int(rng.integers(0, 9))
    if what == 0:
        name = "pose.json"
        _rewrite_json(work / name, lambda p: p["probe_point_m"].__setitem__(0, float("nan")))
    elif what == 1:
        name = "pose.json"
        _rewrite_json(work / name, lambda p: p.__setitem__("probe_normal", [0.0, 0.0, 0.0]))
    elif what == 2:
        name = "pose.json"
        _rewrite_json(work / name, lambda p: p.__setitem__("probe_pose", (2 * np.eye(4)).tolist()))
    elif what == 3:
        name = "calibration.json"

        def far(c):
            c["T_C_L"][0][3] += 100.0
            c["translation_m"][0] += 100.0
        _rewrite_json(work / name, far)
    elif what == 4:
        name = "calibration.json"
        _rewrite_json(work / name, lambda c: c.__setitem__("residuals_m", "many"))
    elif what == 5:
        name = "sweeps.npz"
        _npz_edit(work / name, lambda d: d["sweep_index"].__setitem__(slice(0, 10), 7))
    elif what == 6:
        name = "sweeps.npz"
        _npz_edit(work / name, lambda d: d["robot_tcp_poses"].__setitem__((slice(0, 5), 0, 3), 1e9))
    elif what == 7:
        name = ["raw.ply", "clean.ply"][int(rng.integers(0, 2))]
        _ply_header_lie(work / name, rng)
    else:
        name = "raw.ply"
        _ply_far(work / name, rng)
    _update_hash(work, name)
    return True


OPS = ((_op_truncate, 3), (_op_flip, 4), (_op_delete, 2), (_op_rename, 1), (_op_replace_special, 2),
       (_op_manifest_value, 3), (_op_manifest_hash, 1), (_op_manifest_extra, 1), (_op_neutral, 2),
       (_op_consistent_invalid, 3))


def mutate(work: Path, rng) -> tuple[list[str], bool]:
    weights = np.array([w for _, w in OPS], float)
    names, refuse = [], False
    for _ in range(int(rng.integers(1, 4))):
        fn = OPS[int(rng.choice(len(OPS), p=weights / weights.sum()))][0]
        try:
            refuse |= bool(fn(work, rng))
        except Exception:  # noqa: BLE001 - the operation met an earlier one's damage: the folder is what it is
            pass
        names.append(fn.__name__[4:])
    return names, refuse


def must_refuse(master: Path, work: Path) -> bool:
    """The hash oracle: some listed file differs from the original under a manifest hash that
    does not match it, has no valid hash, is not a regular file, or the manifest is unusable."""
    try:
        m = json.loads((work / "session.json").read_text())
        files = m["files"]
        assert isinstance(files, dict) and all(isinstance(e, dict) for e in files.values())
    except Exception:  # noqa: BLE001 - anything unreadable must be refused
        return True
    kinds = _kinds()
    for kind, entry in files.items():
        if kind not in kinds:
            return True
        p = work / kinds[kind]
        if p.is_symlink() or not p.is_file():
            return True
        data = p.read_bytes()
        want = entry.get("sha256")
        if not isinstance(want, str) or len(want) != 64:
            return True
        if (master / kinds[kind]).is_file() and data != (master / kinds[kind]).read_bytes() and _sha(data) != want:
            return True
        if _sha(data) != want:
            return True
    return False


# ---------------------------------------------------------------------- one command, in-process
def _run_cli(argv: list[str]) -> dict:
    """main(argv) with the stderr file descriptor captured (C libraries' lines count too)."""
    from echogui.cli import main

    with tempfile.TemporaryFile() as err:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)
        exc = None
        t0 = time.perf_counter()
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 2
        except BaseException as e:  # noqa: BLE001 - an exception out of main() is a traceback
            rc, exc = None, "".join(traceback.format_exception_only(type(e), e)).strip()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        err.seek(0)
        text = err.read().decode("utf-8", "replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    tb = exc is not None or "Traceback" in text or rc not in (0, 2, 3) or (rc == 2 and len(lines) != 1)
    return {"rc": rc, "lines": lines[:3], "traceback": tb, "exception": exc, "s": time.perf_counter() - t0}


def _gui_open(work: Path) -> dict:
    from echogui.core.errors import InputError
    from echogui.gui.session_controller import SessionController
    from echogui.gui.settings import AppSettings

    c = SessionController(AppSettings())
    try:
        problems = c.open_session(work)
        out = {"outcome": "refused" if problems else "accepted", "detail": problems[:1]}
    except InputError as exc:
        out = {"outcome": "refused", "detail": [str(exc)]}
    except (OSError, ValueError, KeyError) as exc:  # the window catches these, with a poor message
        out = {"outcome": "unclear", "detail": [f"{type(exc).__name__}: {exc}"]}
    except Exception as exc:  # noqa: BLE001 - escapes the window's slot: a traceback
        out = {"outcome": "traceback", "detail": [f"{type(exc).__name__}: {exc}"]}
    finally:
        c._attach_log  # noqa: B018 - the handler stays with the controller; drop it
        if c._log_handler is not None:
            import logging
            logging.getLogger().removeHandler(c._log_handler)
            c._log_handler.close()
    return out


def _zip_ok(out: Path, work: Path) -> bool:
    """An export holds only files the folder lists (or the manifest and log), byte for byte."""
    allowed = set(FILES) | {"session.json", "log.txt"}
    with zipfile.ZipFile(out) as z:
        for info in z.infolist():
            name = Path(info.filename).name
            p = work / name
            if name not in allowed or p.is_symlink() or not p.is_file() or z.read(info) != p.read_bytes():
                return False
    return True


def one_mutation(base: Path, i: int, seed: int) -> dict:
    from echogui.core.session import Session

    master, work, outside = base / "master", base / "work" / "session", base / "outside"
    rng = np.random.default_rng([seed, i])
    if work.parent.exists():
        shutil.rmtree(work.parent)
    work.parent.mkdir()
    shutil.copytree(master, work)
    ops, flagged = mutate(work, rng)
    refuse = flagged or must_refuse(master, work)
    before = tree_state(base, skip=("work", "outside/out.zip"))
    res = {"i": i, "ops": ops, "must_refuse": refuse, "commands": {}}

    r = _run_cli(["session", "open", str(work)])
    res["commands"]["open"] = _classify(r, refuse)
    g = _gui_open(work)
    g["wrong"] = g["outcome"] == "accepted" and refuse
    res["commands"]["gui open"] = g
    out = outside / "out.zip"
    if out.exists():
        out.unlink()
    r = _run_cli(["session", "export", str(work), "-o", str(out)])
    c = _classify(r, refuse)
    if r["rc"] == 0 and not _zip_ok(out, work):
        c["wrong"] = True
    res["commands"]["export"] = c
    r = _run_cli(["session", "reprocess", str(work), "--method", METHOD])
    c = _classify(r, refuse)
    if r["rc"] in (0, 3) and not refuse:
        try:
            got = np.array(Session.open(work).load_pose()["probe_point_m"])
            want = np.array(json.loads((master / "pose.json").read_text())["probe_point_m"])
            c["wrong"] = c["wrong"] or not (np.linalg.norm(got - want) <= 1e-3)
        except Exception:  # noqa: BLE001 - it said it succeeded but left no readable pose
            c["wrong"] = True
    res["commands"]["reprocess"] = c
    after = tree_state(base, skip=("work", "outside/out.zip"))
    res["outside_changed"] = sorted(set(before.items()) ^ set(after.items()))[:3]
    return res


def _classify(r: dict, refuse: bool) -> dict:
    if r["traceback"]:
        outcome = "traceback"
    elif r["rc"] == 2:
        outcome = "refused"
    else:
        outcome = "accepted"
    return {"outcome": outcome, "wrong": outcome == "accepted" and refuse, "rc": r["rc"],
            "detail": (r["exception"] and [r["exception"]]) or r["lines"][:1], "s": round(r["s"], 2)}


def worker(base: Path, seed: int) -> int:
    """Read mutation indices on stdin, answer one JSON line each."""
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PySide6.QtCore import QCoreApplication
    app = QCoreApplication.instance() or QCoreApplication([])  # noqa: F841 - SessionController is a QObject
    # The commands print summaries: the channel to the driver is a copy of stdout, and stdout
    # itself goes nowhere.
    channel = os.fdopen(os.dup(1), "w", buffering=1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    sys.stdout = open(os.devnull, "w")
    for line in sys.stdin:
        i = int(line)
        try:
            res = one_mutation(base, i, seed)
        except Exception as exc:  # noqa: BLE001 - the campaign's own failure, reported
            res = {"i": i, "error": f"{type(exc).__name__}: {exc}"}
        channel.write(json.dumps(res, default=str) + "\n")
    return 0


# ---------------------------------------------------------------------- the driver
def run(n: int, seed: int, script: Path, log=print) -> dict:
    base = Path(tempfile.mkdtemp(prefix="echogui-faults-"))
    try:
        (base / "outside").mkdir()
        (base / "outside" / "canary.txt").write_text("a file outside every session: must never change\n")
        t0 = time.perf_counter()
        built = build_session(base / "build")
        shutil.copytree(built, base / "master")
        shutil.rmtree(base / "build")
        master_state = tree_state(base / "master")
        log(f"sessions: real session built in {time.perf_counter() - t0:.1f} s")
        results, crashes, hangs, proc = [], 0, 0, None
        i = 0
        while i < n:
            if proc is None:
                proc = subprocess.Popen([sys.executable, str(script), "--sessions-worker", str(base),
                                         "--seed", str(seed)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=subprocess.DEVNULL, text=True, bufsize=1)
            proc.stdin.write(f"{i}\n")
            proc.stdin.flush()
            ready, _, _ = select.select([proc.stdout], [], [], HANG_S)
            line = proc.stdout.readline() if ready else ""
            if not line:
                if ready:
                    crashes += 1
                    results.append({"i": i, "crash": proc.wait()})
                else:
                    hangs += 1
                    results.append({"i": i, "hang": True})
                    proc.kill()
                    proc.wait()
                proc = None
            else:
                results.append(json.loads(line))
            i += 1
        if proc is not None:
            proc.stdin.close()
            proc.wait(30)
        original_intact = tree_state(base / "master") == master_state
        return summarise(results, crashes, hangs, original_intact)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def summarise(results, crashes, hangs, original_intact) -> dict:
    cmds = ("open", "gui open", "export", "reprocess")
    table = {c: {"refused": 0, "accepted": 0, "unclear": 0, "traceback": 0, "wrong": 0} for c in cmds}
    examples, errors, outside = [], [], 0
    for r in results:
        if "error" in r:
            errors.append(r["error"])
            continue
        if "commands" not in r:
            continue
        outside += bool(r["outside_changed"])
        for c in cmds:
            o = r["commands"][c]
            table[c][o["outcome"]] += 1
            table[c]["wrong"] += bool(o.get("wrong"))
            if (o["outcome"] in ("traceback", "unclear") or o.get("wrong")) and len(examples) < 12:
                examples.append(f"#{r['i']} {c} {o['outcome']}{' WRONG' if o.get('wrong') else ''} "
                                f"after {'+'.join(r['ops'])}: {(o.get('detail') or [''])[0][:160]}")
    tracebacks = sum(t["traceback"] for t in table.values())
    targets = {
        "session crashes": (crashes, 0), "session hangs": (hangs, 0), "session tracebacks": (tracebacks, 0),
        "session unclear messages (GUI)": (table["gui open"]["unclear"], 0),
        "session silent wrong results": (sum(t["wrong"] for t in table.values()), 0),
        "session mutations that wrote outside the folder": (outside, 0),
        "original session damaged": (int(not original_intact), 0),
        "campaign errors (sessions)": (len(errors), 0),
    }
    return {"n": len(results), "table": table, "examples": examples + errors[:3], "targets": targets}


def report(res: dict) -> list[str]:
    lines = [f"{res['n']} mutations; per command: clean refusals / accepted / unclear / tracebacks / silent wrong"]
    for c, t in res["table"].items():
        lines.append(f"  {c:10s} {t['refused']:5d} {t['accepted']:5d} {t['unclear']:5d} {t['traceback']:5d} "
                     f"{t['wrong']:5d}")
    lines += [f"  e.g. {e}" for e in res["examples"]]
    return lines

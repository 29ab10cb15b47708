"""The warm estimator's process: `python -m echogui.workflow.estimator_worker`.

Loads what every estimate needs once (the templates, the atlases and their multi-start clouds,
the shape model's members), says so (`{"ready": ...}`), then answers estimate requests
from stdin on stdout (`workflow.estimator_wire` frames) until stdin closes. A request is
{"estimate": {the Estimate page's choices}} with the points in its npz; while it runs the
worker sends {"progress": [stage, fraction]} frames and reads {"cancel": true} frames
(then the estimate ends between stages with {"stopped": true}); it ends with {"result": tree}
+ arrays, or {"error": one line, "traceback": ...}.

{"prepare": choices} with the points preprocesses a scan ahead of its estimate (sent when the
scan is there, before the operator asks): no answer, and a failure only logged (the estimate
then preprocesses and reports it). The last one is kept: an estimate of the same points with
the same preprocessing parameters and axes starts from it (preprocessing is deterministic,
so the pose is the same)."""

from __future__ import annotations

import hashlib
import os
import sys
import threading
import time
import traceback


def main() -> int:
    t0 = time.perf_counter()
    try:
        os.nice(5)  # as workflow.child_process: the GUI and the device threads come first
    except (AttributeError, OSError):
        pass
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a stray print must not corrupt the frames
    from echogui.workflow import estimator_wire as wire

    lock = threading.Lock()

    def send(header, arrays=None):
        with lock:
            wire.write_frame(stdout, header, arrays)

    try:
        templates = _warm()
    except Exception as exc:  # reported to the app; it falls back to a cold child per estimate
        send({"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(), "warmup": True})
        return 2
    send({"ready": True, "warmup_s": time.perf_counter() - t0, "pid": os.getpid()})

    requests: list = []
    cv = threading.Condition()
    cancel = threading.Event()
    closed = threading.Event()

    def reader():
        try:
            while True:
                header, arrays = wire.read_frame(stdin)
                if header.get("cancel"):
                    cancel.set()
                    continue
                if "estimate" in header:
                    # cleared here, in the order of the frames: a cancel that arrives while a
                    # request queued behind a prepare waits is kept for it
                    cancel.clear()
                with cv:
                    requests.append((header, arrays))
                    cv.notify()
        except (EOFError, wire.WireError):
            pass
        finally:
            closed.set()
            with cv:
                cv.notify()

    threading.Thread(target=reader, name="estimator-requests", daemon=True).start()
    from echogui.core.estimate import estimate
    from echogui.core.preprocessing import preprocess
    from echogui.workflow.control import Stopped, Throttled
    from echogui.workflow.estimate import estimate_params

    ahead: dict = {}  # the last prepared scan: {"key": ..., "pre": PreprocessResult}

    while True:
        with cv:
            while not requests and not closed.is_set():
                cv.wait()
            if not requests:
                return 0
            header, arrays = requests.pop(0)
        t_req = time.perf_counter()
        if "prepare" in header:
            try:
                params = estimate_params(**header["prepare"])
                key = _scan_key(arrays["points"], params)
                if ahead.get("key") != key:
                    ahead.clear()
                    ahead.update(key=key, pre=preprocess(arrays["points"], params.preprocess, params.head_axis,
                                                         params.anterior_axis))
            except Exception:  # noqa: BLE001 - the estimate will preprocess and report it
                ahead.clear()
                print("estimator: preparing a scan failed:\n" + traceback.format_exc(), file=sys.stderr)
            continue

        def progress(stage, fraction):
            send({"progress": [stage, float(fraction)]})

        throttled = Throttled(progress)

        def report(stage, fraction):
            throttled(stage, fraction)
            if cancel.is_set():
                raise Stopped()

        try:
            params = estimate_params(**header["estimate"])
            pre = ahead.get("pre") if ahead.get("key") == _scan_key(arrays["points"], params) else None
            result = estimate(arrays["points"], params, progress=report, templates=templates, preprocessed=pre)
        except Stopped:
            send({"stopped": True})
        except Exception as exc:
            text = str(exc).strip().splitlines()
            send({"error": f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__,
                  "traceback": traceback.format_exc()})
        else:
            tree, out = wire.encode(result)
            send({"result": tree, "compute_s": time.perf_counter() - t_req}, out)


def _scan_key(points, params) -> tuple:
    """What a scan's preprocessing depends on: its points (exactly) and the parameters."""
    import numpy as np  # imported late, as the rest: the process is niced before it loads anything

    pts = np.ascontiguousarray(points, dtype=float)
    return (hashlib.sha256(pts.tobytes()).hexdigest(), pts.shape, repr(params.preprocess), params.head_axis,
            params.anterior_axis)


def _warm() -> dict:
    """Everything an estimate loads that does not depend on the scan, kept by this process."""
    from echogui.core.estimate import load_templates
    from echogui.core.registration import RegistrationParams
    from echogui.core.registration.multiatlas import prepare

    templates = load_templates("auto")
    prepare(RegistrationParams())
    return templates


if __name__ == "__main__":
    raise SystemExit(main())

"""One node as a task, possibly in a worker process: find it cached or run its stage into a
fresh tmp/ folder and commit the outputs to the cache. A task never raises: it returns the
node's record (ran, cached by early cutoff, failed, skipped because something upstream failed).
"""

from __future__ import annotations

import json
import os
import shutil
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from .acquire import acquire_files
from .cache import Cache, Corrupt, Entry, key_of
from .errors import InputError, PipelineError, StageFailed, WorkspaceFault
from .loader import load_pipeline
from .params import make_params
from .planning import changes, key_material
from .stage import StageContext
from .workspace import Workspace, fault_message, space_problem


def new_record(label: str, stage: str, item: str | None, **fields: Any) -> dict[str, Any]:
    """A node's record, as the run report, progress lines and state read it: a skipped node
    unless ``fields`` say otherwise."""
    record = {
        "label": label,
        "stage": stage,
        "item": item,
        "status": "skipped",
        "key": None,
        "reason": "",
        "seconds": 0.0,
        "outputs": {},
        "material": None,
        "error": None,
        "exit_code": 0,
        "traceback": None,
        "warnings": [],
        "fault": False,
    }
    record.update(fields)
    return record


def execute_node(spec_json: str, *upstream: Any) -> dict[str, Any]:
    """Run one node, or find it cached. Never raises: the record says what happened."""
    spec = json.loads(spec_json)
    ups = [json.loads(u) if isinstance(u, str) else u for u in upstream]
    by_label = {u["label"]: u for u in ups}
    record = new_record(spec["label"], spec["stage"], spec["item"])
    blocked = sorted(u["label"] for u in ups if u["status"] in ("failed", "skipped"))
    if blocked:
        record["reason"] = f"upstream {', '.join(blocked)} did not complete"
        return record
    started = time.perf_counter()
    workspace = Workspace(Path(spec["workspace"]))
    try:
        taken = acquire_files(spec) if spec.get("acquire") else None
        material = key_material(spec, by_label)
        key = key_of(material)
        record.update(key=key, material=material)
        cache = workspace.cache
        reason = spec.get("note")
        if not spec["force"]:
            try:
                entry = cache.lookup(spec["stage"], key)
            except Corrupt as exc:
                entry, reason = None, f"cache entry was corrupt ({exc}); recomputed"
            if entry is not None:
                record.update(
                    status="cached",
                    outputs=outputs_of(entry),
                    warnings=list(entry.warnings),
                    reason=taken or "upstream re-ran with the same bytes",
                )
                return strictly(spec, record)
        else:
            reason = "forced"
        record["reason"] = "; ".join(
            r for r in (taken, reason or "; ".join(changes(spec["previous"], material))) if r
        )
        entry = run_stage(spec, by_label, cache, workspace.tmp, key, material)
        if entry.replaced:
            record["reason"] += (
                "; the entry under this key held other bytes: replaced "
                "(the old one is in quarantine/)"
            )
        record.update(status="ran", outputs=outputs_of(entry), warnings=list(entry.warnings))
        strictly(spec, record)
    except Exception as exc:  # noqa: BLE001 - a record, never a raise (see the docstring)
        fail(record, spec["label"], exc, workspace.root)
    finally:
        record["seconds"] = round(time.perf_counter() - started, 3)
    return record


def fail(record: dict[str, Any], label: str, exc: BaseException, root: Path) -> None:
    """Mark ``record`` failed by ``exc``. A full disk, a read-only or forbidden workspace is
    said as such, with the path and the free space, whatever the stage made of it (a library
    that cannot write says "cannot write x.exr" and nothing of why)."""
    fault = fault_message(exc) if isinstance(exc, OSError) else None
    if fault is None and not isinstance(exc, (InputError, WorkspaceFault)):
        fault = space_problem(root)
    if fault is not None:
        record.update(
            status="failed",
            error=f"{label}: {fault}",
            fault=True,
            exit_code=WorkspaceFault.exit_code,
            traceback=traceback.format_exc(),
        )
    elif isinstance(exc, PipelineError):
        record.update(
            status="failed",
            error=f"{label}: {exc}",
            exit_code=exc.exit_code,
            fault=isinstance(exc, WorkspaceFault),
            traceback=traceback.format_exc(),
        )
    else:  # a bug in a stage: report it, keep the rest of the run going
        record.update(
            status="failed",
            exit_code=StageFailed.exit_code,
            error=f"{label}: {type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(),
        )


def strictly(spec: Mapping[str, Any], record: dict[str, Any]) -> dict[str, Any]:
    """Under --strict a node that fell back (its warnings) fails, as bad input would."""
    if spec.get("strict") and record["warnings"] and record["status"] in ("ran", "cached"):
        record.update(
            status="failed",
            exit_code=InputError.exit_code,
            error=f"{spec['label']}: {record['warnings'][0]} (--strict: a fallback "
            f"is an error; fix the input or run without --strict)",
        )
    return record


def outputs_of(entry: Entry) -> dict[str, dict[str, str]]:
    return {
        name: {"path": str(entry.output_path(name)), "sha256": entry.digest(name)}
        for name in entry.outputs
    }


def run_stage(
    spec: Mapping[str, Any],
    upstream: Mapping[str, Mapping[str, Any]],
    cache: Cache,
    tmp_root: Path,
    key: str,
    material: Mapping[str, Any],
) -> Entry:
    stage = load_pipeline(spec["pipeline"]).stage(spec["stage"])
    params = make_params(stage.name, stage.params, spec["params"])

    def resolve(value: Any) -> Any:
        if value is None:
            return None
        if "upstream" in value:
            return Path(upstream[value["upstream"]]["outputs"][value["output"]]["path"])
        if "items" in value:
            return {i: resolve(v) for i, v in value["items"].items()}
        if "file" in value:
            return Path(value["file"])
        return value["builtin"]

    tmp_root.mkdir(parents=True, exist_ok=True)
    tmp = (
        tmp_root
        / f"{stage.name}-{spec['item'] or '_'}-{key[:12]}-{os.getpid()}-{time.monotonic_ns()}"
    )
    tmp.mkdir()
    try:
        ctx = StageContext(
            stage,
            spec["item"],
            {n: resolve(v) for n, v in spec["inputs"].items()},
            tmp,
            {**spec["settings"], **spec["unkeyed"]},
            {k: tuple(v) for k, v in spec["items"].items()},
            mapper_for(spec["scheduler"], spec["jobs"]),
            spec["jobs"],
        )
        stage.run(ctx, params)
        for name, rel in stage.outputs.items():
            if not (tmp / rel.rstrip("/")).exists():
                raise StageFailed(f"did not write its output {name!r} ({rel})")
        return cache.commit(tmp, stage.name, key, material, stage.outputs, ctx.warnings)
    except Exception as exc:
        # Judged before tmp/ is cleared: the stage's half-written files still hold the space.
        fault = (fault_message(exc) if isinstance(exc, OSError) else None) or space_problem(
            tmp_root
        )
        if fault is not None:
            raise WorkspaceFault(fault) from exc
        raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def mapper_for(scheduler: str, jobs: int) -> Callable[[Callable, list], list] | None:
    """How ctx.map fans work out: in order here, on local worker processes, or on the
    cluster's workers. Processes rather than threads: the work that needs fanning out (GL
    rendering, for one) holds the GIL, and the contract (module-level func, plain-data work)
    already lets it travel."""
    if scheduler == "sync" or jobs <= 1:
        return None
    if scheduler in ("threads", "processes"):

        def process_map(func: Callable, work: list) -> list:
            if len(work) <= 1:
                return [func(w) for w in work]
            from .children import process_pool

            with process_pool(min(jobs, len(work))) as pool:
                return list(pool.map(func, work))

        return process_map

    def cluster_map(func: Callable, work: list) -> list:
        from distributed import get_client, worker_client

        try:
            with worker_client() as client:
                return client.gather(client.map(func, work, pure=False))
        except ValueError:  # not inside a worker: the node runs locally, the work goes out
            client = get_client()
            return client.gather(client.map(func, work, pure=False))

    return cluster_map

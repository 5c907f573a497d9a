"""The schedulers: the nodes left to run go to dask as one graph, in this process (sync,
threads), on local processes, on a local cluster or on a dask scheduler at tcp://host:port.
dask is imported only when something is to run.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from .errors import InputError
from .task import execute_node

SCHEDULERS = ("sync", "threads", "processes", "local-cluster")


def check_scheduler(scheduler: str) -> None:
    if scheduler not in SCHEDULERS and not scheduler.startswith("tcp://"):
        raise InputError(
            f"--scheduler {scheduler}: unknown; use one of {', '.join(SCHEDULERS)} "
            f"or tcp://host:port"
        )


def dispatch(
    to_run: Mapping[str, dict[str, Any]],
    known: Mapping[str, dict[str, Any]],
    scheduler: str,
    jobs: int,
    on_record: Callable[[dict[str, Any]], None] | None,
) -> dict[str, dict[str, Any]]:
    """Run the remaining nodes as one dask graph; returns their records."""
    dsk: dict[Any, Any] = {}
    for label, spec in to_run.items():
        args = [("node", up) if up in to_run else json.dumps(known[up]) for up in spec["upstream"]]
        dsk[("node", label)] = (execute_node, json.dumps(spec), *args)
    keys = list(dsk)
    if scheduler.startswith("tcp://") or scheduler == "local-cluster":
        return run_distributed(dsk, keys, scheduler, jobs, on_record)
    return run_local(dsk, keys, scheduler, jobs, on_record)


def run_local(
    dsk: Mapping[Any, Any],
    keys: list,
    scheduler: str,
    jobs: int,
    on_record: Callable[[dict[str, Any]], None] | None,
) -> dict[str, dict[str, Any]]:
    """Run the graph in this process (sync, threads) or on local processes; each record goes
    to ``on_record`` as its task finishes."""
    import dask
    from dask.callbacks import Callback

    def posttask(key: Any, result: Any, dsk: Any, state: Any, worker_id: Any) -> None:
        if on_record:
            on_record(result)

    get = {"sync": dask.get, "threads": dask.threaded.get, "processes": dask.multiprocessing.get}[
        scheduler
    ]
    kwargs = {} if scheduler == "sync" else {"num_workers": jobs}
    if scheduler == "processes":
        from .children import die_with_parent

        kwargs["initializer"] = die_with_parent
    with Callback(posttask=posttask):
        results = get(dsk, keys, **kwargs)
    return {r["label"]: r for r in results}


def run_distributed(
    dsk: Mapping[Any, Any],
    keys: list,
    scheduler: str,
    jobs: int,
    on_record: Callable[[dict[str, Any]], None] | None,
) -> dict[str, dict[str, Any]]:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    try:
        if scheduler == "local-cluster":
            cluster = LocalCluster(
                n_workers=jobs,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=5)
            except OSError as exc:
                raise InputError(
                    f"--scheduler {scheduler}: no dask scheduler answers there "
                    f"({exc}); start one with `dask scheduler` or check the address"
                )
        with client:
            sample = json.loads(next(iter(dsk.values()))[1])
            if scheduler != "local-cluster" and not workers_see(client, sample["workspace"]):
                # The workers cannot read this workspace: stages run here and only their
                # ctx.map work (plain data) goes to the cluster.
                return run_local(dsk, keys, "threads", jobs, on_record)
            futures = client.get(dict(dsk), keys, sync=False)
            out = {}
            for future in as_completed(futures):
                record = future.result()
                out[record["label"]] = record
                if on_record:
                    on_record(record)
            return out
    finally:
        if cluster is not None:
            cluster.close()


def workers_see(client: Any, workspace: str) -> bool:
    token = Path(workspace) / ".lock"
    try:
        seen = client.run(os.path.exists, str(token))
    except Exception:
        return False
    return bool(seen) and all(seen.values())

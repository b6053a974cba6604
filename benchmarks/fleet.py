"""Fleet benchmark (issue 17): `python -m benchmarks.fleet` (or `python -m benchmarks fleet`) writes
benchmarks/results/fleet.json and fleet.md.

One fleet of real processes on this machine (harness/fleet.py): API replicas (`imitator serve`) and
`imitator worker`s on one fresh PostgreSQL database, one RabbitMQ queue and one shared data directory. In one run:

* animation throughput with 1 and then 2 API replicas: the same N POST /v1/animations (GLB, 2 s of speech), the
  same client concurrency, alternating over the replicas; requests per second, p50 / p99 latency;
* enrolment throughput with 1 and then 2 workers: M enrolments on M fresh profiles submitted at once; jobs per
  minute, submit-to-end p50 / p99. The workers run a stand-in for the adaptation (harness.fleet.cpu_pipeline:
  a fixed amount of CPU time, then the generic decoder published), because the real torch adaptation takes
  minutes per job: this measures the queue, the claims and leases, the child processes and the cores, not the
  adaptation's own speed;
* the fault run (benchmarks/fleet_load.FaultRun): the issue's 200 animations and 16 enrolments alternating over 2
  replicas with 2 workers while a worker is killed mid-job (kill -9), a replica is killed (kill -9; restarted on its
  port) and RabbitMQ is restarted (rabbitmqctl stop_app / start_app); then the checks (nothing stuck, no lost
  version, one version per job, every 201 downloadable from both replicas) with the counts and recovery times.

Every process runs on the same cores (2 here, shared with other work): two replicas cannot double the throughput
of one when one already keeps a core busy; the figures are what was measured, not a scaling claim."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from harness.fleet import Fleet, amqp_queue, pg_database, rabbitmq_start_app, wait_broker

from .fleet_load import FaultRun, animation_throughput, enrolment_throughput, verify

OUT = Path(__file__).resolve().parent / "results"


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(
    out_dir: Path = OUT,
    animations: int = 200,
    enrolments: int = 16,
    profiles: int = 8,
    throughput_requests: int = 100,
    concurrency: int = 4,
    enrol_jobs: int = 8,
    work_s: float = 1.5,
    rounds: int = 3,
) -> dict:
    res: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
        },
        "settings": {
            "lease_s": 2.0,
            "imitator_threads": 1,
            "max_concurrent_animations": 1,
            "stand_in_adaptation_cpu_s": work_s,
        },
    }
    wait_broker(timeout_s=10)
    with tempfile.TemporaryDirectory(prefix="imitator-fleet-") as tmp, pg_database() as db, amqp_queue() as q:
        fleet = Fleet(Path(tmp), db, q, lease_s=2.0, work_s=work_s)
        try:
            fleet.start_api()
            fleet.start_api()
            fleet.start_worker()
            # 1 and 2 replicas alternately, `rounds` times each, so drifting background load (other work on these
            # cores) hits both alike; the idle second replica costs next to nothing while one replica is measured
            rounds_1, rounds_2 = [], []
            for k in range(rounds):
                log(f"animations, round {k + 1} of {rounds}: 1 replica, then 2")
                rounds_1.append(animation_throughput(fleet, [0], throughput_requests, concurrency))
                rounds_2.append(animation_throughput(fleet, [0, 1], throughput_requests, concurrency))
            one, two = pooled(rounds_1), pooled(rounds_2)
            res["animation_throughput"] = {
                "one_replica": one,
                "two_replicas": two,
                "speedup": round(two["rps"] / one["rps"], 2),
                "rounds": {"one_replica": rounds_1, "two_replicas": rounds_2},
            }
            log(json.dumps(res["animation_throughput"]))
            log("enrolments, 1 worker")  # the second worker is started after this measurement
            e1 = enrolment_throughput(fleet, enrol_jobs, "tp1")
            fleet.start_worker()
            log("enrolments, 2 workers")
            e2 = enrolment_throughput(fleet, enrol_jobs, "tp2")
            res["enrolment_throughput"] = {
                "one_worker": e1,
                "two_workers": e2,
                "speedup": round(e2["jobs_per_min"] / e1["jobs_per_min"], 2),
            }
            log(json.dumps(res["enrolment_throughput"]))
            log(f"fault run: {animations} animations, {enrolments} enrolments")
            fr = FaultRun(
                fleet, animations=animations, enrolments=enrolments, profiles=profiles, concurrency=concurrency
            )
            summary = fr.run()
            res["fault_run"] = {"run": summary, **verify(fr)}
            log(json.dumps(res["fault_run"]["checks"]))
        finally:
            try:
                wait_broker(timeout_s=5)
            except Exception:
                rabbitmq_start_app()
                wait_broker(timeout_s=60)
            fleet.stop()
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "fleet.json").write_text(json.dumps(res, indent=1) + "\n")
    (out_dir / "fleet.md").write_text(markdown(res))
    return res


def pooled(rounds: list[dict]) -> dict:
    """Rounds of one setting taken together: total requests over total wall time; the latency percentiles of the
    rounds' requests (from their per-round p50/p99, which is what is kept: the median of the rounds' values)."""
    import statistics

    out = dict(rounds[0])
    out["requests"] = sum(r["requests"] for r in rounds)
    out["ok"] = sum(r["ok"] for r in rounds)
    out["wall_s"] = round(sum(r["wall_s"] for r in rounds), 2)
    out["rps"] = round(out["ok"] / out["wall_s"], 2)
    for k in ("p50_ms", "p99_ms", "mean_ms", "max_ms"):
        out[k] = round(statistics.median(r[k] for r in rounds), 1)
    out["rps_per_round"] = [r["rps"] for r in rounds]
    out["per_replica"] = {k: sum(r["per_replica"][k] for r in rounds) for k in rounds[0]["per_replica"]}
    return out


def markdown(res: dict) -> str:
    a, e, f = res["animation_throughput"], res["enrolment_throughput"], res["fault_run"]
    ev = f["run"]["events"]
    br, rk, wk = ev["broker_restart"], ev["replica_kill"], ev["worker_kill"]
    lines = [
        "# Fleet benchmark (issue 17)",
        "",
        f"`python -m benchmarks.fleet` on this machine ({res['machine']['cpus']} cores, shared with other work; "
        f"load average at start {res['machine']['load_avg_at_start']}), finished {res['finished']}. Real processes: "
        "`imitator serve` replicas and `imitator worker`s on one PostgreSQL database, one RabbitMQ queue and one "
        "shared data directory. Raw figures: `fleet.json`.",
        "",
        "**All processes share the same 2 cores**: a second replica or worker cannot add cores, so these figures do "
        "not show how a fleet on separate hosts scales; they show that requests and jobs spread over the replicas "
        "and workers and what the queue and the extra processes cost.",
        "",
        "## Animation throughput, 1 vs 2 API replicas (same run, same client)",
        "",
        f"{a['rounds']['one_replica'][0]['requests']} `POST /v1/animations` per round (GLB, "
        f"{a['one_replica']['audio_s']:g} s of speech), "
        f"{a['one_replica']['concurrency']} concurrent clients, alternating over the replicas; each replica "
        "`IMITATOR_THREADS=1`, `IMITATOR_MAX_CONCURRENT_ANIMATIONS=1`.",
        "",
        f"1 and 2 replicas measured alternately, {len(a['rounds']['one_replica'])} rounds each (both replicas run "
        "throughout); requests/s = all rounds' requests over their wall time; p50 / p99 = the median of the "
        "rounds' values.",
        "",
        "| replicas | ok | requests/s | requests/s per round | p50 ms | p99 ms | per replica |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in (a["one_replica"], a["two_replicas"]):
        lines.append(
            f"| {r['replicas']} | {r['ok']}/{r['requests']} | {r['rps']} | {r['rps_per_round']} | "
            f"{r['p50_ms']} | {r['p99_ms']} | {r['per_replica']} |"
        )
    lines += [
        "",
        f"2 replicas / 1 replica: **{a['speedup']}x** requests per second.",
        "",
        "## Enrolment throughput, 1 vs 2 workers",
        "",
        f"{e['one_worker']['jobs']} enrolments on fresh profiles submitted at once. The workers run a stand-in for the "
        f"adaptation ({res['settings']['stand_in_adaptation_cpu_s']} s of CPU time in the worker's child, then the "
        "generic decoder published through the real publish / version swap), because the real adaptation (about 5-20 s "
        "of torch per job on these cores, benchmarks/results/enrol.md) would dominate the run: this "
        "measures the queue, leases, child processes and cores, not the adaptation.",
        "",
        "| workers | succeeded | jobs/min | submit-to-end p50 s | p99 s |",
        "|---|---|---|---|---|",
    ]
    for r in (e["one_worker"], e["two_workers"]):
        lines.append(
            f"| {r['workers']} | {r['succeeded']}/{r['jobs']} | {r['jobs_per_min']} | "
            f"{r['p50_ms'] / 1000:.2f} | {r['p99_ms'] / 1000:.2f} |"
        )
    an, en = f["animations"], f["enrolments"]
    lines += [
        "",
        f"2 workers / 1 worker: **{e['speedup']}x** jobs per minute. With 1 worker a job took "
        f"{e['one_worker']['wall_s'] / e['one_worker']['jobs']:.2f} s of wall time, of which "
        f"{res['settings']['stand_in_adaptation_cpu_s']} s is the stand-in's CPU; the rest is the worker's child "
        "process (Python start-up, reading the clips, the smoke test that animates the clip with the new version "
        "on onnxruntime), the publish and swap, and the queue.",
        "",
        "## Fault run",
        "",
        f"{an['requests']} animations and {en['submitted']} enrolments (on {f['profiles']['count']} profiles) "
        "alternating over 2 replicas, 2 workers, `IMITATOR_LEASE_S=2`. Meanwhile, in this order: a worker killed "
        "(kill -9) while a job ran on it (a new worker started); replica 2 killed (kill -9), the load going on "
        "on replica 1, then restarted on its port; RabbitMQ stopped (`rabbitmqctl stop_app`) and started again. "
        f"Whole run: {f['run']['wall_s']} s.",
        "",
        "| check | result |",
        "|---|---|",
    ]
    lines += [f"| {k.replace('_', ' ')} | {'yes' if v else '**NO**'} |" for k, v in f["checks"].items()]
    lines += [
        "",
        "| count | value |",
        "|---|---|",
        f"| animation responses | {an['status_counts']} (p50 {an.get('p50_ms')} ms, p99 {an.get('p99_ms')} ms) |",
        f"| requests sent again to the other replica after a connection error | {an['failovers']} |",
        f"| downloads checked (each 201 from both replicas, bytes equal) | {an['downloads_checked']} |",
        f"| enrolments | {en['status_counts']} |",
        f"| enrolments taken over after a lost worker (attempts > 1) | {en['retried_after_a_lost_worker']} |",
        "| enrolments submitted while the broker was down (202, sent when it was back) | "
        f"{en['submitted_during_broker_outage']} |",
        f"| failure reasons | {en['failed_reasons'] or 'none'} |",
        f"| profile versions at the end | {f['profiles']['versions']} |",
        "",
        "| recovery | seconds |",
        "|---|---|",
        f"| worker killed mid-job -> that job succeeded on another worker | {wk['job_ended_after_kill_s']} |",
        f"| replica killed -> restarted and ready | {rk['restarted_ready_after_kill_s']} |",
        f"| broker stopped for | {br['outage_s']} |",
        f"| `start_app` -> broker accepting connections | {br['broker_accepting_after_start_s']} |",
        f"| `start_app` -> both replicas' /readyz 200 | {br['replicas_ready_after_start_s']} |",
        f"| `start_app` -> a worker claimed a job again (consumers reconnected; Dramatiq restarts a consumer "
        f"after 3 s) | {br.get('first_job_claimed_after_start_s')} |",
        f"| `start_app` -> the enrolments submitted during the outage ended (they queue behind the others) | "
        f"{br.get('outage_enrolments_ended_after_start_s', 'n/a')} |",
        "",
        f"During the outage both replicas' `/readyz` answered {[r['status'] for r in br['readyz_during_outage']]} "
        f"(`{br['readyz_during_outage'][0]['detail']}`).",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--animations", type=int, default=200)
    ap.add_argument("--enrolments", type=int, default=16)
    ap.add_argument("--profiles", type=int, default=8)
    ap.add_argument("--throughput-requests", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--enrol-jobs", type=int, default=8)
    ap.add_argument("--work-s", type=float, default=1.5)
    a = ap.parse_args(argv)
    res = run(
        a.out,
        a.animations,
        a.enrolments,
        a.profiles,
        a.throughput_requests,
        a.concurrency,
        a.enrol_jobs,
        a.work_s,
        a.rounds,
    )
    print(markdown(res))
    return 0 if all(res["fault_run"]["checks"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())

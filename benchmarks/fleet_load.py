"""The load a fleet (harness/fleet.py) is driven with, the fault run, and the checks made afterwards;
shared by tests/test_fleet.py (small numbers) and benchmarks/fleet.py (the issue's 200 animations and 16 enrolments).

Clients behave like a load balancer in front of the replicas: requests alternate between them, and a request whose
connection fails (its replica was just killed) is sent once more to the other replica; both are counted. Nothing
else is retried, so every other failure shows in the counts."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np

from harness.audio import speech
from harness.fleet import KEY, Fleet, clip, rabbitmq_start_app, rabbitmq_stop_app, wait_broker, wav

AUTH = {"Authorization": f"Bearer {KEY}"}
TERMINAL = ("succeeded", "failed")
EXT = {"glb": "glb", "npz": "npz"}


class Client:
    """Alternating, fail-over HTTP calls to the fleet's live replicas (one httpx client per thread)."""

    def __init__(self, fleet: Fleet, replicas: list[int] | None = None):
        self.fleet = fleet
        self.replicas = replicas  # None: all of the fleet's replicas
        self.down: set[int] = set()  # replicas the fault controller took out (killed, restarting)
        self.failovers = 0
        self.transport_errors: list[str] = []
        self._local = threading.local()
        self._lock = threading.Lock()

    def _http(self) -> httpx.Client:
        c = getattr(self._local, "c", None)
        if c is None:
            c = self._local.c = httpx.Client(timeout=120, headers=AUTH)
        return c

    def order(self, hint: int) -> list[int]:
        live = [
            i
            for i in (self.replicas if self.replicas is not None else range(len(self.fleet.apis)))
            if i not in self.down
        ]
        if not live:
            live = list(self.replicas if self.replicas is not None else range(len(self.fleet.apis)))
        k = hint % len(live)
        return live[k:] + live[:k]

    def call(self, hint: int, method: str, path: str, **kw) -> tuple[httpx.Response, int]:
        last = None
        for n, r in enumerate(self.order(hint)[:2]):
            try:
                return self._http().request(method, self.fleet.apis[r].url + path, **kw), r
            except httpx.TransportError as e:  # the replica died or is restarting: the other one gets it
                last = e
                with self._lock:
                    self.transport_errors.append(f"replica {r} {method} {path}: {type(e).__name__}")
                    if n == 0:
                        self.failovers += 1
        raise last


# ---------------------------------------------------------------- animations
def animate(client: Client, i: int, audio: bytes, profile_id: str | None = None, fmt: str = "glb") -> dict:
    data = {"format": fmt}
    if profile_id:
        data["profile_id"] = profile_id
    t0 = time.monotonic()
    rec = {"i": i, "t": t0, "format": fmt, "profile_id": profile_id}
    try:
        r, replica = client.call(i, "POST", "/v1/animations", files={"audio": ("a.wav", audio)}, data=data)
    except httpx.TransportError as e:
        rec.update(status="transport-error", error=str(e), latency_s=time.monotonic() - t0)
        return rec
    rec.update(status=r.status_code, replica=replica, latency_s=time.monotonic() - t0)
    if r.status_code == 201:
        rec["id"] = r.json()["id"]
        rec["profile_version"] = r.json()["profile_version"]
    else:
        rec["error"] = r.text[:300]
    return rec


def percentiles(xs: list[float]) -> dict:
    if not xs:
        return {}
    a = np.asarray(xs) * 1000
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 1),
        "p99_ms": round(float(np.percentile(a, 99)), 1),
        "mean_ms": round(float(a.mean()), 1),
        "max_ms": round(float(a.max()), 1),
    }


def animation_throughput(fleet: Fleet, replicas: list[int], n: int, concurrency: int, audio_s: float = 2.0) -> dict:
    """n POST /v1/animations (glb, `audio_s` s of speech) from `concurrency` client threads, alternating over
    `replicas`; requests per second over the wall time, and the latency percentiles."""
    client = Client(fleet, replicas)
    audio = wav(speech(audio_s, seed=1))
    for r in replicas:  # warm each replica (first-request costs)
        animate(client, r, audio)
    t0 = time.monotonic()
    with ThreadPoolExecutor(concurrency) as pool:
        recs = list(pool.map(lambda i: animate(client, i, audio), range(n)))
    wall = time.monotonic() - t0
    ok = [r for r in recs if r["status"] == 201]
    return {
        "replicas": len(replicas),
        "requests": n,
        "concurrency": concurrency,
        "audio_s": audio_s,
        "ok": len(ok),
        "wall_s": round(wall, 2),
        "rps": round(len(ok) / wall, 2),
        **percentiles([r["latency_s"] for r in ok]),
        "per_replica": {str(k): sum(1 for r in ok if r.get("replica") == k) for k in replicas},
    }


# ---------------------------------------------------------------- enrolments
def create_profiles(client: Client, n: int, tag: str) -> list[str]:
    out = []
    for i in range(n):
        r, _ = client.call(i, "POST", "/v1/profiles", json={"name": f"{tag}-{i}"})
        assert r.status_code == 201, r.text
        out.append(r.json()["id"])
    return out


def submit_enrolment(client: Client, hint: int, profile_id: str, seed: int) -> tuple[str, int]:
    """-> (job id, the status code the submission got). A 409 after a fail-over (the killed replica stored the job,
    its answer was lost) adopts the profile's active job."""
    files = [("clip", ("c.npz", clip(4.0, seed))), ("audio", ("a.wav", wav(speech(4.0, seed))))]
    r, _ = client.call(hint, "POST", f"/v1/profiles/{profile_id}/enrolment", files=files)
    if r.status_code == 202:
        return r.json()["job_id"], 202
    if r.status_code == 409:
        p, _ = client.call(hint, "GET", f"/v1/profiles/{profile_id}")
        return p.json()["last_enrolment"]["job_id"], 409
    raise AssertionError(f"enrolment submission: {r.status_code} {r.text[:300]}")


def job_status(client: Client, hint: int, job_id: str) -> dict:
    r, _ = client.call(hint, "GET", f"/v1/jobs/{job_id}")
    assert r.status_code == 200, r.text
    return r.json()


def wait_jobs(client: Client, job_ids: list[str], timeout_s: float) -> dict[str, float]:
    """job id -> monotonic time it was first seen ended; fails after timeout_s."""
    done: dict[str, float] = {}
    deadline = time.monotonic() + timeout_s
    i = 0
    while len(done) < len(job_ids):
        for j in job_ids:
            if j not in done:
                i += 1
                try:
                    if job_status(client, i, j)["status"] in TERMINAL:
                        done[j] = time.monotonic()
                except httpx.TransportError:
                    pass
        assert time.monotonic() < deadline, f"jobs not ended after {timeout_s} s: {set(job_ids) - set(done)}"
        time.sleep(0.1)
    return done


def enrolment_throughput(fleet: Fleet, n: int, tag: str, timeout_s: float = 600) -> dict:
    """n enrolments on n fresh profiles, submitted at once (alternating replicas); jobs per minute from the first
    submission to the last job ended, and each job's submit-to-end time."""
    client = Client(fleet)
    profiles = create_profiles(client, n, tag)
    t0 = time.monotonic()
    submitted = {}
    for i, p in enumerate(profiles):
        job, _ = submit_enrolment(client, i, p, seed=i)
        submitted[job] = time.monotonic()
    done = wait_jobs(client, list(submitted), timeout_s)
    wall = max(done.values()) - t0
    statuses = [job_status(client, 0, j)["status"] for j in submitted]
    return {
        "workers": sum(1 for w in fleet.workers if w.alive()),
        "jobs": n,
        "succeeded": statuses.count("succeeded"),
        "wall_s": round(wall, 2),
        "jobs_per_min": round(60 * n / wall, 2),
        **percentiles([done[j] - submitted[j] for j in submitted]),
    }


# ---------------------------------------------------------------- the fault run
class FaultRun:
    """Animations and enrolments alternating across both replicas while a worker is killed mid-job (kill -9), a
    replica is killed (kill -9; the load goes on on the other one; the replica is restarted) and the broker is
    restarted (rabbitmqctl stop_app / start_app; started again in a finally). The animations are released in four
    quotas, one per phase, so each fault happens with load in flight; the enrolments are spread over them, the last
    one submitted during the broker outage."""

    OUTAGE_AT = 0.55  # the broker is restarted once this fraction of the animations is done

    def __init__(
        self,
        fleet: Fleet,
        animations: int,
        enrolments: int,
        profiles: int,
        concurrency: int = 3,
        audio_s: float = 1.0,
        broker_outage_s: float = 3.0,
    ):
        assert len(fleet.apis) == 2 and len(fleet.workers) == 2
        self.fleet, self.n_anim, self.n_enrol, self.n_profiles = fleet, animations, enrolments, profiles
        self.concurrency, self.outage_s = concurrency, broker_outage_s
        self.client = Client(fleet)
        self.audio = wav(speech(audio_s, seed=2))
        self.anims: list[dict] = []
        self.jobs: list[dict] = []  # {"job_id", "profile_id", "submitted", "code", "replica_hint"}
        self.quota = 0
        self.taken = 0
        self.cv = threading.Condition()
        self.events: dict = {}
        self.errors: list[str] = []
        self.broker_down = threading.Event()
        self.outage_over = threading.Event()

    # load threads --------------------------------------------------------------------------
    def _animation_worker(self, profiles: list[str]) -> None:
        while True:
            with self.cv:
                while self.taken >= self.quota and self.taken < self.n_anim:
                    self.cv.wait(0.5)
                if self.taken >= self.n_anim:
                    return
                i = self.taken
                self.taken += 1
            ready = [p for p in profiles if p in self.ready_profiles]
            pid = ready[i % len(ready)] if ready and i % 2 else None  # every other one with a profile
            rec = animate(self.client, i, self.audio, pid, "glb" if i % 3 else "npz")
            with self.cv:
                self.anims.append(rec)
                self.cv.notify_all()

    def _enrolment_driver(self, profiles: list[str]) -> None:
        """All but the last enrolment spread over the animations before the broker restart (the k-th waits for its
        share of them); the last one is submitted while the broker is down, to a profile with no active job."""
        try:
            last: dict[str, str] = {}
            before_outage = max(1, self.n_enrol - 1)
            for k in range(self.n_enrol):
                if k == self.n_enrol - 1 and self.n_enrol > 1:
                    deadline = time.monotonic() + 300  # (or after it, should the run not get that far)
                    while not (self.broker_down.is_set() or self.outage_over.is_set()) and time.monotonic() < deadline:
                        time.sleep(0.05)
                    p = self._idle_profile(profiles, last, k)
                else:
                    with self.cv:
                        while len(self.anims) < k * int(self.n_anim * self.OUTAGE_AT) // before_outage:
                            self.cv.wait(0.5)
                    p = profiles[k % len(profiles)]
                if p in last:  # one enrolment per profile at a time (else 409)
                    wait_jobs(self.client, [last[p]], timeout_s=300)
                    if job_status(self.client, k, last[p])["status"] == "succeeded":
                        self.ready_profiles.add(p)
                job, code = submit_enrolment(self.client, k, p, seed=100 + k)
                last[p] = job
                self.jobs.append(
                    {
                        "job_id": job,
                        "profile_id": p,
                        "submitted": time.monotonic(),
                        "code": code,
                        "during_broker_outage": self.broker_down.is_set(),
                    }
                )
        except Exception as e:  # reported by run(); the test fails on it
            self.errors.append(f"enrolment driver: {type(e).__name__}: {e}")

    def _wait_submitted(self, count: int, timeout_s: float = 600) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.jobs) < count and not self.errors:
            assert time.monotonic() < deadline, f"{len(self.jobs)} of {count} enrolments submitted after {timeout_s} s"
            time.sleep(0.1)

    def _idle_profile(self, profiles: list[str], last: dict[str, str], k: int, timeout_s: float = 10) -> str:
        """A profile whose enrolments have all ended (jobs already on a worker go on during a broker outage)."""
        deadline = time.monotonic() + timeout_s
        while True:
            for p in profiles:
                if p not in last or job_status(self.client, k, last[p])["status"] in TERMINAL:
                    return p
            if time.monotonic() > deadline:
                return profiles[k % len(profiles)]
            time.sleep(0.1)

    def _release(self, fraction: float) -> None:
        with self.cv:
            self.quota = min(self.n_anim, int(round(self.n_anim * fraction)))
            self.cv.notify_all()

    def _wait_anims(self, count: int, timeout_s: float = 300) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cv:
            while len(self.anims) < min(count, self.n_anim):
                assert time.monotonic() < deadline, f"{len(self.anims)} of {count} animations after {timeout_s} s"
                self.cv.wait(0.5)

    # faults --------------------------------------------------------------------------------
    def _running_job(self, timeout_s: float = 120) -> tuple[str, str]:
        """A job a worker is running right now (mid-adaptation): (job id, its worker's pid)."""
        import psycopg

        deadline = time.monotonic() + timeout_s
        with psycopg.connect(self.fleet.database_url, autocommit=True) as c:
            while time.monotonic() < deadline:
                row = c.execute(
                    "SELECT id, lease_owner FROM jobs WHERE status = 'running' AND stage LIKE 'adapting%' "
                    "AND lease_owner IS NOT NULL ORDER BY started_at LIMIT 1"
                ).fetchone()
                if row:
                    return row[0], row[1].split(":")[1]
                time.sleep(0.03)
        raise AssertionError(f"no job running after {timeout_s} s")

    def _kill_worker_mid_job(self) -> None:
        job_id, pid = self._running_job()
        victim = next(w for w in self.fleet.workers if str(w.popen.pid) == pid and w.alive())
        t0 = time.monotonic()
        self.fleet.kill9(victim)
        self.fleet.start_worker()  # the fleet keeps two workers (an orchestrator would restart it)
        t_end = wait_jobs(self.client, [job_id], timeout_s=120)[job_id]
        j = job_status(self.client, 0, job_id)
        self.events["worker_kill"] = {
            "job_id": job_id,
            "killed_pid": int(pid),
            "job_status": j["status"],
            "job_ended_after_kill_s": round(t_end - t0, 2),
        }

    def _first_claim_after(self, wall: float, timeout_s: float = 60) -> float | None:
        """Seconds from `wall` (time.time()) until a worker claimed a job (workers consuming again), None if no
        job was claimed in timeout_s (nothing was queued)."""
        import psycopg

        deadline = time.monotonic() + timeout_s
        with psycopg.connect(self.fleet.database_url, autocommit=True) as c:
            while time.monotonic() < deadline:
                t = c.execute("SELECT min(started_at) FROM jobs WHERE started_at > %s", (wall,)).fetchone()[0]
                if t is not None:
                    return round(t - wall, 2)
                time.sleep(0.05)
        return None

    def _kill_replica(self, index: int = 1) -> None:
        victim = self.fleet.apis[index]
        before = self.client.failovers
        t0 = time.monotonic()
        self.fleet.kill9(victim)  # requests in flight on it fail and go to the other replica
        self._wait_anims(len(self.anims) + max(2, self.n_anim // 20))  # load goes on on the survivor alone
        self.client.down.add(index)
        served_alone = len(self.anims)
        self.fleet.start_api(index)  # same port: as a restarted pod behind its service
        ready = time.monotonic() - t0
        self.client.down.discard(index)
        self.events["replica_kill"] = {
            "replica": index,
            "restarted_ready_after_kill_s": round(ready, 2),
            "failovers": self.client.failovers - before,
            "animations_done_when_restarted": served_alone,
        }

    def _restart_broker(self) -> None:
        ev: dict = {}
        t0 = time.monotonic()
        rabbitmq_stop_app()
        self.broker_down.set()
        try:
            ev["stop_app_s"] = round(time.monotonic() - t0, 2)
            ready = [httpx.get(f"{a.url}/readyz", timeout=10) for a in self.fleet.apis]
            ev["readyz_during_outage"] = [
                {
                    "status": r.status_code,
                    "broker_reachable": r.json().get("broker_reachable"),
                    "detail": r.json().get("detail"),
                }
                for r in ready
            ]
            # enrolments submitted now get their 202 (the job is stored) and are sent when the broker is back
            deadline = time.monotonic() + max(self.outage_s, 15)
            while (
                time.monotonic() < deadline
                and (time.monotonic() - t0 < self.outage_s or not any(j["during_broker_outage"] for j in self.jobs))
                and len(self.jobs) < self.n_enrol
            ):
                time.sleep(0.1)
        finally:
            self.broker_down.clear()
            self.outage_over.set()
            t1, t1_wall = time.monotonic(), time.time()
            rabbitmq_start_app()
        ev["outage_s"] = round(t1 - t0, 2)
        ev["start_app_s"] = round(time.monotonic() - t1, 2)
        wait_broker()
        ev["broker_accepting_after_start_s"] = round(time.monotonic() - t1, 2)
        for a in self.fleet.apis:
            self.fleet.wait_ready(a, 60)  # /readyz checks the broker too
        ev["replicas_ready_after_start_s"] = round(time.monotonic() - t1, 2)
        ev["first_job_claimed_after_start_s"] = self._first_claim_after(t1_wall)
        during = [j["job_id"] for j in self.jobs if j["during_broker_outage"]]
        ev["enrolments_submitted_during_outage"] = len(during)
        if during:
            done = wait_jobs(self.client, during, timeout_s=180)
            ev["outage_enrolments_ended_after_start_s"] = round(max(done.values()) - t1, 2)
        self.events["broker_restart"] = ev

    # the run -------------------------------------------------------------------------------
    def run(self) -> dict:
        t0 = time.monotonic()
        profiles = create_profiles(self.client, self.n_profiles, "fleet")
        self.profiles = profiles
        self.ready_profiles: set[str] = set()
        threads = [
            threading.Thread(target=self._animation_worker, args=(profiles,), daemon=True)
            for _ in range(self.concurrency)
        ]
        threads.append(threading.Thread(target=self._enrolment_driver, args=(profiles,), daemon=True))
        for t in threads:
            t.start()
        self._release(0.25)
        self._kill_worker_mid_job()  # the first enrolment is submitted at once
        self._wait_anims(int(self.n_anim * 0.25))
        self._release(0.5)
        self._wait_anims(int(self.n_anim * 0.30))
        self._kill_replica(1)
        self._wait_anims(int(self.n_anim * 0.5))
        self._release(0.75)
        self._wait_anims(int(self.n_anim * self.OUTAGE_AT))
        self._wait_submitted(self.n_enrol - 1)  # the last enrolment is the outage's
        self._restart_broker()
        self._release(1.0)
        for t in threads:
            t.join(timeout=600)
        jobs = [j["job_id"] for j in self.jobs]
        ended = wait_jobs(self.client, jobs, timeout_s=300) if jobs else {}
        self.wall_s = time.monotonic() - t0
        return {
            "wall_s": round(self.wall_s, 2),
            "events": self.events,
            "driver_errors": self.errors,
            "all_jobs_ended_after_start_s": round(max(ended.values()) - t0, 2) if ended else None,
        }


# ---------------------------------------------------------------- afterwards
def verify(run: FaultRun) -> dict:
    """Counts and the checks of the issue, read back from the database, the disk and both replicas."""
    import psycopg

    fleet = run.fleet
    with psycopg.connect(fleet.database_url, autocommit=True) as c:
        jobs = c.execute("SELECT id, profile_id, status, error, attempts, version, stage FROM jobs").fetchall()
        profs = {r[0]: (r[1], r[2]) for r in c.execute("SELECT id, version, version_key FROM profiles").fetchall()}
    ours = {j["job_id"] for j in run.jobs}
    jobs = [j for j in jobs if j[0] in ours]
    stuck = [j[0] for j in jobs if j[2] not in TERMINAL]
    unclear = [j[0] for j in jobs if j[2] == "failed" and not (j[3] or "").strip()]
    lost_versions, version_conflicts = [], []
    for pid in run.profiles:
        version, key = profs[pid]
        made = sorted(j[5] for j in jobs if j[1] == pid and j[2] == "succeeded")
        if made != list(range(1, len(made) + 1)) or version != len(made):
            lost_versions.append({"profile": pid, "version": version, "versions_made": made})
        if len(set(made)) != len(made):
            version_conflicts.append(pid)
        if version and not (fleet.data_dir / "blobs" / key).is_dir():
            lost_versions.append({"profile": pid, "missing_version_dir": key})
    two_versions = [j[0] for j in jobs if j[2] == "succeeded" and j[5] is None]
    anims = run.anims
    ok = [a for a in anims if a["status"] == 201]
    undownloadable = []
    for a in ok:
        bodies = []
        for r in range(len(fleet.apis)):
            resp = httpx.get(
                f"{fleet.apis[r].url}/v1/animations/{a['id']}.{EXT[a['format']]}", headers=AUTH, timeout=60
            )
            bodies.append(resp.content if resp.status_code == 200 else None)
        if None in bodies or len(set(bodies)) != 1:
            undownloadable.append(a["id"])
    codes: dict[str, int] = {}
    for a in anims:
        codes[str(a["status"])] = codes.get(str(a["status"]), 0) + 1
    status_counts: dict[str, int] = {}
    for j in jobs:
        status_counts[j[2]] = status_counts.get(j[2], 0) + 1
    checks = {
        "no_job_stuck": not stuck,
        "every_failure_has_a_reason": not unclear,
        "no_profile_lost_a_version": not lost_versions,
        "one_version_per_job": not two_versions and not version_conflicts,
        "every_201_downloadable_from_both_replicas": not undownloadable,
        "no_5xx": not any(str(a["status"]).startswith("5") for a in anims),
        "every_animation_201": len(ok) == len(anims),
        "all_enrolments_submitted": len(run.jobs) == run.n_enrol,
    }
    return {
        "checks": checks,
        "animations": {
            "requests": len(anims),
            "status_counts": codes,
            "downloads_checked": 2 * len(ok),
            "failovers": run.client.failovers,
            **percentiles([a["latency_s"] for a in ok]),
        },
        "enrolments": {
            "submitted": len(run.jobs),
            "status_counts": status_counts,
            "retried_after_a_lost_worker": sum(1 for j in jobs if j[4] > 1),
            "failed_reasons": sorted({j[3] for j in jobs if j[2] == "failed"}),
            "submitted_during_broker_outage": sum(1 for j in run.jobs if j["during_broker_outage"]),
            "adopted_after_409": sum(1 for j in run.jobs if j["code"] == 409),
        },
        "profiles": {"count": len(run.profiles), "versions": sorted(profs[p][0] for p in run.profiles)},
        "problems": {
            "stuck": stuck,
            "unclear_failures": unclear,
            "lost_versions": lost_versions,
            "two_versions": two_versions + version_conflicts,
            "undownloadable": undownloadable[:20],
            "transport_errors": run.client.transport_errors[:20],
            "driver_errors": run.errors,
        },
    }

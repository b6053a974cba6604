"""Dockerfile, docker-compose.yml and .dockerignore: there is no Docker engine on these machines, so these
tests check the files against the project they package (Makefile DEBS, requirements-lock.txt pins,
service settings, package.json) and fail when either side drifts. `docker compose config` (or the
v1 `docker-compose config`) is run when a compose CLI is installed; skipped otherwise."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "docker-compose.yml"
DOCKERIGNORE = ROOT / ".dockerignore"


# --- helpers ------------------------------------------------------------------------------------


def dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) in order; comment lines dropped (also inside continuations, as Docker
    does), backslash continuations joined."""
    out, buf = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    assert not buf, "Dockerfile ends inside a line continuation"
    return out


def final_stage(ins: list[tuple[str, str]]) -> list[tuple[str, str]]:
    last = max(i for i, (k, _) in enumerate(ins) if k == "FROM")
    return ins[last:]


def arg_value(ins, name: str) -> str:
    for k, v in ins:
        if k == "ARG" and v.startswith(name + "="):
            return shlex.split(v[len(name) + 1 :])[0]
    raise AssertionError(f"no ARG {name}= in the Dockerfile")


def env_values(ins) -> dict[str, str]:
    env = {}
    for k, v in ins:
        if k == "ENV":
            for tok in shlex.split(v):
                key, eq, val = tok.partition("=")
                assert eq, f"ENV uses the legacy 'ENV key value' form: {v}"
                env[key] = val
    return env


def makefile_var(name: str) -> str:
    m = re.search(rf"^{name}\s*:?=\s*(.+)$", (ROOT / "Makefile").read_text(), re.M)
    assert m, f"no {name} in the Makefile"
    return m.group(1).strip()


def lock_pin(pkg: str) -> str:
    for line in (ROOT / "requirements-lock.txt").read_text().splitlines():
        m = re.match(rf"^{re.escape(pkg)}==(\S+)", line.strip(), re.I)
        if m:
            return m.group(1)
    raise AssertionError(f"{pkg} is not pinned in requirements-lock.txt")


@pytest.fixture(scope="module")
def ins():
    return dockerfile_instructions(DOCKERFILE.read_text())


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


def settings_fields() -> set[str]:
    from imitator.service.settings import Settings

    return {f"IMITATOR_{n.upper()}" for n in Settings.model_fields}


# --- Dockerfile ---------------------------------------------------------------------------------


def test_base_images_pinned(ins):
    froms = [v.split()[0] for k, v in ins if k == "FROM"]
    assert froms
    for image in froms:
        name, _, tag = image.partition(":")
        assert tag and tag != "latest", f"FROM {image}: pin a tag"
    final = final_stage(ins)[0][1].split()[0]
    assert final == "python:3.11-slim-bookworm", final
    # the image's Python must be the one pyproject allows
    req = re.search(r'requires-python\s*=\s*"([^"]+)"', (ROOT / "pyproject.toml").read_text()).group(1)
    assert ">=3.11" in req and "<3.12" in req, req


def test_debian_packages_equal_makefile_debs(ins):
    assert arg_value(ins, "DEBS").split() == makefile_var("DEBS").split()
    run = " ".join(v for k, v in final_stage(ins) if k == "RUN" and "apt-get install" in v)
    assert "$DEBS" in run or "${DEBS}" in run, "the apt-get install line must install $DEBS"
    assert "rm -rf /var/lib/apt/lists" in run


def test_python_dependencies_from_the_lock(ins):
    runs = [v for k, v in final_stage(ins) if k == "RUN"]
    pip = " ".join(r for r in runs if "pip install" in r)
    assert "-r requirements-lock.txt" in pip
    torch = lock_pin("torch")
    assert torch == "2.13.0+cpu", f"the lock pins torch=={torch}; update the Dockerfile's index if that changed"
    if torch.endswith("+cpu"):  # local version: only on the PyTorch CPU index
        assert "--extra-index-url https://download.pytorch.org/whl/cpu" in pip
    for pinned in re.findall(r"torch==(\S+)", pip):  # no second, different torch pin
        assert pinned == torch
    mp = re.search(r"mediapipe==(\S+)", (ROOT / "Makefile").read_text()).group(1)
    assert re.search(rf"--no-deps mediapipe=={re.escape(mp)}\b", pip), (
        "mediapipe pin/--no-deps differs from the Makefile"
    )
    assert re.search(r"pip install --no-deps (-e )?\.", pip), "the project itself is installed with --no-deps"
    copies = [v for k, v in final_stage(ins) if k == "COPY"]
    assert any(c.split()[0] == "requirements-lock.txt" for c in copies)


def test_runs_as_non_root_user(ins):
    stage = final_stage(ins)
    users = [(i, v) for i, (k, v) in enumerate(stage) if k == "USER"]
    assert users, "no USER: the image would run as root"
    i, user = users[-1]
    assert user.split(":")[0] not in ("root", "0"), user
    cmd_at = max(j for j, (k, _) in enumerate(stage) if k == "CMD")
    assert i < cmd_at
    # the data directory is created for that user
    uid = user.split(":")[0]
    assert any(k == "RUN" and re.search(rf"chown {re.escape(uid)}(:\S+)? /data", v) for k, v in stage)


def test_service_settings_port_healthcheck_cmd(ins):
    stage = final_stage(ins)
    env = env_values(stage)
    fields = settings_fields()
    for k in env:
        if k.startswith("IMITATOR_"):
            assert k in fields, f"Dockerfile sets {k}, which service.settings.Settings does not read"
    assert env["IMITATOR_HOST"] == "0.0.0.0"
    assert env["IMITATOR_DATA_DIR"] == "/data"
    assert "IMITATOR_API_KEYS" not in env, "keys must come from the run time environment, not the image"
    workdir = [v for k, v in stage if k == "WORKDIR"][-1]
    for var, rel in (
        ("IMITATOR_MODEL_DIR", "assets/default_model/export"),
        ("IMITATOR_RUN_DIR", "assets/default_model"),
    ):
        assert env[var] == f"{workdir}/{rel}"
        assert (ROOT / rel).is_dir(), f"{rel} is missing from the repository"
    assert (ROOT / "assets/default_model/export/metadata.json").exists()
    expose = [v for k, v in stage if k == "EXPOSE"]
    assert expose and expose[-1].split("/")[0] == env["IMITATOR_PORT"] == "8000"
    hc = [v for k, v in stage if k == "HEALTHCHECK"]
    assert hc and "/healthz" in hc[-1] and "CMD" in hc[-1]
    cmd = [v for k, v in stage if k == "CMD"][-1]
    assert cmd.replace(" ", "") == '["imitator","serve"]'
    assert 'imitator = "imitator.cli:app"' in (ROOT / "pyproject.toml").read_text()


def test_three_js_for_the_web_page(ins):
    import json

    pkg = json.loads((ROOT / "package.json").read_text())
    assert "three" in pkg.get("dependencies", {}), "three must stay a runtime (non-dev) dependency"
    from imitator.service.settings import Settings

    # the service serves three.js from ./node_modules (relative to its working directory, the image's WORKDIR)
    assert Settings(_env_file=None).node_modules_dir == Path("node_modules")
    assert any(k == "RUN" and "npm ci --omit=dev" in v for k, v in ins)
    workdir = [v for k, v in final_stage(ins) if k == "WORKDIR"][-1]
    assert any(
        k == "COPY" and v.startswith("--from=") and v.split()[-1] in ("./node_modules", f"{workdir}/node_modules")
        for k, v in final_stage(ins)
    )


# --- .dockerignore ------------------------------------------------------------------------------


def test_dockerignore():
    pats = [p.strip() for p in DOCKERIGNORE.read_text().splitlines() if p.strip() and not p.startswith("#")]
    for must in (".venv", "node_modules", "data", "runs", ".git", ".env"):
        assert must in pats, f".dockerignore must exclude {must}"
    needed = [
        "assets",
        "requirements-lock.txt",
        "package.json",
        "package-lock.json",
        "pyproject.toml",
        "service",
        "runtime",
        "imitator",
    ]
    for p in pats:
        for n in needed:
            assert p.lstrip("/").rstrip("/") != n and not n.startswith(p.rstrip("*").rstrip("/") + "/"), (
                f".dockerignore pattern {p!r} excludes {n}, which the image needs"
            )
    for n in needed:
        assert (ROOT / n).exists()


# --- docker-compose.yml -------------------------------------------------------------------------


def _volume_targets(svc: dict) -> dict[str, str]:
    out = {}
    for v in svc.get("volumes", []):
        src, _, rest = v.partition(":")
        out[rest.split(":")[0]] = src
    return out


def test_compose_services_share_the_data_volume(compose):
    """Each mode's API and its workers on one data volume; the two modes on different ones (the embedded API
    sweeps its data directory's staging at start, which would cut a fleet worker's export short)."""
    services = compose["services"]
    assert {"api", "api-scale", "worker"} <= set(services)
    named = set(compose.get("volumes") or {})
    for name in ("api", "api-scale", "worker"):
        svc = services[name]
        data_dir = svc["environment"]["IMITATOR_DATA_DIR"]
        vol = _volume_targets(svc).get(data_dir)
        assert vol in named, f"{name}: IMITATOR_DATA_DIR {data_dir} is not on a named volume"
        assert svc["build"]["context"] == "." and svc["build"]["dockerfile"] == "Dockerfile"
    data_volume = lambda name: _volume_targets(services[name])[services[name]["environment"]["IMITATOR_DATA_DIR"]]  # noqa: E731
    assert data_volume("api-scale") == data_volume("worker") != data_volume("api")


def test_compose_api(compose):
    api = compose["services"]["api"]
    env = api["environment"]
    fields = settings_fields()
    for k in env:
        assert k in fields, f"compose sets {k}, which service.settings.Settings does not read"
    assert env["IMITATOR_HOST"] == "0.0.0.0"
    # the key is required from the environment / .env (`:?` makes compose refuse to start without it)
    assert re.fullmatch(r"\$\{IMITATOR_API_KEYS:\?[^}]+\}", env["IMITATOR_API_KEYS"]), env["IMITATOR_API_KEYS"]
    port = str(env.get("IMITATOR_PORT", "8000"))
    assert any(str(p).split(":")[-1].split("/")[0] == port for p in api["ports"])
    assert "/healthz" in " ".join(api["healthcheck"]["test"])
    assert api["command"] == ["imitator", "serve"]


def test_compose_default_is_embedded(compose):
    """A plain `docker compose up` starts only the embedded API: no profile, no database or queue server."""
    services = compose["services"]
    default = {n for n, svc in services.items() if not svc.get("profiles")}
    assert default == {"api"}, default
    env = services["api"]["environment"]
    assert "IMITATOR_QUEUE_URL" not in env and "IMITATOR_DATABASE_URL" not in env
    assert "IMITATOR_WORKERS" in env and not str(env["IMITATOR_WORKERS"]).startswith("0")
    # the embedded dispatcher starts the enrolment workers itself (service/processes.py builds their command)
    assert "start_worker(" in (ROOT / "service" / "jobs.py").read_text()
    assert "imitator.service.worker" in (ROOT / "service" / "processes.py").read_text()


def test_compose_scale_profile(compose):
    """`--profile scale`: postgres, rabbitmq, API x2, worker x2, each with a health check; the API replicas and
    workers on that PostgreSQL and that RabbitMQ, started once both are healthy."""
    services = compose["services"]
    scale = {n for n, svc in services.items() if "scale" in (svc.get("profiles") or [])}
    assert scale == {"postgres", "rabbitmq", "api-scale", "worker"}, scale
    for name in scale:
        assert services[name].get("healthcheck", {}).get("test"), f"{name} has no health check"
    assert services["api-scale"]["deploy"]["replicas"] == 2 and services["worker"]["deploy"]["replicas"] == 2
    assert services["worker"]["command"] == ["imitator", "worker"]
    assert services["api-scale"]["command"] == ["imitator", "serve"]
    assert "def worker(" in (ROOT / "imitator" / "cli" / "serving.py").read_text()  # the command exists
    fields = settings_fields()
    pg_user = services["postgres"]["environment"]["POSTGRES_USER"]
    mq_user = services["rabbitmq"]["environment"]["RABBITMQ_DEFAULT_USER"]
    for name in ("api-scale", "worker"):
        svc, env = services[name], services[name]["environment"]
        for k in env:
            assert k in fields, f"{name} sets {k}, which service.settings.Settings does not read"
        assert re.match(rf"postgresql://{pg_user}:[^@]+@postgres:5432/", env["IMITATOR_DATABASE_URL"]), env
        assert re.match(rf"amqp://{mq_user}:[^@]+@rabbitmq:5672/", env["IMITATOR_QUEUE_URL"]), env
        assert svc["depends_on"] == {
            "postgres": {"condition": "service_healthy"},
            "rabbitmq": {"condition": "service_healthy"},
        }
        for image_name in (services["postgres"]["image"], services["rabbitmq"]["image"]):
            tag = image_name.partition(":")[2]
            assert tag and tag != "latest", image_name
    api_env = services["api-scale"]["environment"]
    assert re.fullmatch(r"\$\{IMITATOR_API_KEYS:\?[^}]+\}", api_env["IMITATOR_API_KEYS"])
    assert "IMITATOR_OWNER_SECRET" in api_env  # the replicas refuse fleet mode without it
    assert "/healthz" in " ".join(services["api-scale"]["healthcheck"]["test"])
    # the worker's health check reads the file the worker touches
    from imitator.service.fleet_worker import ALIVE_FILE

    assert str(ALIVE_FILE) in " ".join(services["worker"]["healthcheck"]["test"])
    # RabbitMQ must not take a running job's message back before the job timeout (its default is 30 min)
    m = re.search(r"consumer_timeout (\d+)", services["rabbitmq"]["environment"]["RABBITMQ_SERVER_ADDITIONAL_ERL_ARGS"])
    assert m and int(m.group(1)) / 1000 > 3600


def _compose_cli() -> list[str] | None:
    if shutil.which("docker"):
        r = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if r.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_compose_config_cli():
    cli = _compose_cli()
    if cli is None:
        pytest.skip("no docker compose / docker-compose CLI installed")
    base = cli + ["-f", str(COMPOSE), "--project-directory", str(ROOT)]
    env = {k: v for k, v in os.environ.items() if k != "IMITATOR_API_KEYS"}
    r = subprocess.run(
        base + ["config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**env, "IMITATOR_API_KEYS": "test-key"},
    )
    assert r.returncode == 0, r.stderr
    if (ROOT / ".env").exists():  # a local .env may hold the key; the missing-key check would not apply
        return
    r = subprocess.run(base + ["config", "-q"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode != 0 and "IMITATOR_API_KEYS" in (r.stderr + r.stdout)


# --- deploy/k8s (plain Kubernetes manifests) ----------------------------------------------------
# No cluster here: the manifests are parsed with PyYAML and checked against the project (settings, the image's
# user, the worker's liveness file and SIGTERM hand-back), and validated against the Kubernetes 1.37 OpenAPI
# schemas that the kubernetes-validate package ships (offline, strict: unknown fields are errors).

K8S = ROOT / "deploy" / "k8s"


@pytest.fixture(scope="module")
def k8s() -> dict[tuple[str, str], dict]:
    docs = {}
    for path in sorted(K8S.glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                key = (doc["kind"], doc["metadata"]["name"])
                assert key not in docs, f"{key} defined twice"
                docs[key] = doc
    return docs


def _container(dep: dict) -> dict:
    containers = dep["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1
    return containers[0]


def _secret_refs(c: dict) -> dict[str, tuple[str, str]]:
    return {
        e["name"]: (e["valueFrom"]["secretKeyRef"]["name"], e["valueFrom"]["secretKeyRef"]["key"])
        for e in c.get("env", [])
        if "secretKeyRef" in e.get("valueFrom", {})
    }


def test_k8s_objects_and_namespace_agnostic(k8s):
    assert set(k8s) == {
        ("ConfigMap", "imitator-config"),
        ("PersistentVolumeClaim", "imitator-data"),
        ("Deployment", "imitator-api"),
        ("Deployment", "imitator-worker"),
        ("Service", "imitator-api"),
    }
    for key, doc in k8s.items():
        assert "namespace" not in doc["metadata"], f"{key}: `kubectl apply -n` picks the namespace"
    secret = yaml.safe_load((K8S / "examples" / "secret.yaml").read_text())
    assert secret["kind"] == "Secret" and "namespace" not in secret["metadata"]


def test_k8s_schema_validation(k8s):
    import kubernetes_validate

    version = "1.37.0"
    docs = list(k8s.values()) + [yaml.safe_load((K8S / "examples" / "secret.yaml").read_text())]
    for doc in docs:
        kubernetes_validate.validate(doc, version, strict=True)  # raises ValidationError
    broken = yaml.safe_load((K8S / "api.yaml").read_text())
    broken["spec"]["replicas"] = "two"  # the validator does catch a bad manifest
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, version, strict=True)
    broken = yaml.safe_load((K8S / "worker.yaml").read_text())
    broken["spec"]["template"]["spec"]["containers"][0]["livenessprobe"] = {}  # a misspelt field (strict)
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, version, strict=True)


def test_k8s_settings_and_secrets(k8s):
    fields = settings_fields()
    config = k8s[("ConfigMap", "imitator-config")]["data"]
    for k in config:
        assert k in fields, f"the ConfigMap sets {k}, which service.settings.Settings does not read"
    secret_keys = set(yaml.safe_load((K8S / "examples" / "secret.yaml").read_text())["stringData"])
    api, worker = (_container(k8s[("Deployment", n)]) for n in ("imitator-api", "imitator-worker"))
    need = {
        "imitator-api": {"IMITATOR_DATABASE_URL", "IMITATOR_QUEUE_URL", "IMITATOR_OWNER_SECRET", "IMITATOR_API_KEYS"},
        "imitator-worker": {"IMITATOR_DATABASE_URL", "IMITATOR_QUEUE_URL"},
    }
    for name, c in (("imitator-api", api), ("imitator-worker", worker)):
        assert c["envFrom"] == [{"configMapRef": {"name": "imitator-config"}}]
        refs = _secret_refs(c)
        assert need[name] <= set(refs), (name, refs)
        for var, (secret, key) in refs.items():
            assert var in fields and secret == "imitator-secrets" and key in secret_keys, (name, var)
        plain = {e["name"] for e in c.get("env", []) if "value" in e}
        assert not plain & {"IMITATOR_API_KEYS", "IMITATOR_OWNER_SECRET", "IMITATOR_DATABASE_URL"}, plain
        assert not set(config) & need[name], "secrets belong in the Secret, not the ConfigMap"
    assert config["IMITATOR_HOST"] == "0.0.0.0"


def test_k8s_api_deployment_and_service(k8s, compose):
    dep = k8s[("Deployment", "imitator-api")]
    c = _container(dep)
    config = k8s[("ConfigMap", "imitator-config")]["data"]
    assert dep["spec"]["replicas"] == 2
    assert c["command"] == ["imitator", "serve"]
    assert c["image"] == compose["services"]["api-scale"]["image"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports["http"] == int(config["IMITATOR_PORT"])
    live, ready = c["livenessProbe"]["httpGet"], c["readinessProbe"]["httpGet"]
    assert live["path"] == "/healthz" and ready["path"] == "/readyz"
    assert live["port"] in ("http", ports["http"]) and ready["port"] in ("http", ports["http"])
    routes = (ROOT / "service" / "routes" / "health.py").read_text()
    assert '"/healthz"' in routes and '"/readyz"' in routes
    svc = k8s[("Service", "imitator-api")]
    assert svc["spec"]["selector"].items() <= labels.items()
    worker_labels = k8s[("Deployment", "imitator-worker")]["spec"]["template"]["metadata"]["labels"]
    assert not svc["spec"]["selector"].items() <= worker_labels.items(), "the Service must not select workers"
    assert [p["targetPort"] for p in svc["spec"]["ports"]] in (["http"], [ports["http"]])


def test_k8s_worker_deployment(k8s, compose):
    dep = k8s[("Deployment", "imitator-worker")]
    c = _container(dep)
    assert dep["spec"]["replicas"] == 2
    assert c["command"] == ["imitator", "worker"]
    assert c["image"] == compose["services"]["worker"]["image"]
    assert "ports" not in c and "readinessProbe" not in c
    from imitator.service.fleet_worker import ALIVE_FILE

    probe = " ".join(c["livenessProbe"]["exec"]["command"])
    assert str(ALIVE_FILE) in probe and "getmtime" in probe
    # the probe's own script works: fresh file -> 0, stale -> 1 (run here against a temp file)
    script = c["livenessProbe"]["exec"]["command"][-1]
    import sys
    import tempfile
    import time as _time

    with tempfile.NamedTemporaryFile() as f:
        probe_code = script.replace(str(ALIVE_FILE), f.name)
        assert subprocess.run([sys.executable, "-c", probe_code], timeout=30).returncode == 0
        os.utime(f.name, (_time.time() - 120, _time.time() - 120))
        assert subprocess.run([sys.executable, "-c", probe_code], timeout=30).returncode == 1
    # SIGTERM hand-back: the child's terminate grace (5 s + 5 s after SIGKILL) and dramatiq's worker.stop timeout
    src = (ROOT / "service" / "fleet_worker.py").read_text()
    stop_ms = int(re.search(r"worker\.stop\(timeout=([\d_]+)\)", src).group(1).replace("_", ""))
    import inspect

    from imitator.service.processes import terminate

    assert "terminate(proc)" in src  # the children are stopped with its default grace
    grace = float(inspect.signature(terminate).parameters["grace_s"].default)
    hand_back_s = stop_ms / 1000 + grace + 5
    assert dep["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] > hand_back_s
    compose_grace = int(str(compose["services"]["worker"]["stop_grace_period"]).rstrip("s"))
    assert dep["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] >= compose_grace > hand_back_s - 5


def test_k8s_shared_volume_resources_and_security(k8s, ins):
    pvc = k8s[("PersistentVolumeClaim", "imitator-data")]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"]
    assert pvc["spec"]["resources"]["requests"]["storage"]
    data_dir = k8s[("ConfigMap", "imitator-config")]["data"]["IMITATOR_DATA_DIR"]
    user = [v for k, v in final_stage(ins) if k == "USER"][-1]
    uid, gid = (int(x) for x in user.split(":"))
    for name in ("imitator-api", "imitator-worker"):
        pod = k8s[("Deployment", name)]["spec"]["template"]["spec"]
        c = _container(k8s[("Deployment", name)])
        vols = {v["name"]: v for v in pod["volumes"]}
        mounts = {m["mountPath"]: m["name"] for m in c["volumeMounts"]}
        assert vols[mounts[data_dir]]["persistentVolumeClaim"]["claimName"] == "imitator-data", name
        sc = pod["securityContext"]
        assert sc["runAsNonRoot"] is True and (sc["runAsUser"], sc["runAsGroup"]) == (uid, gid) and uid != 0
        assert sc["fsGroup"] == gid
        assert c["securityContext"]["allowPrivilegeEscalation"] is False
        assert c["securityContext"]["capabilities"]["drop"] == ["ALL"]
        req = c["resources"]["requests"]
        assert req.get("cpu") and req.get("memory"), name
        assert c["resources"]["limits"].get("memory"), name
        assert pod["terminationGracePeriodSeconds"] >= 20

"""deploy/: every manifest parses, the Ray cluster YAML passes Ray's schema, every entrypoint is a valid command."""

from __future__ import annotations

import contextlib
import copy
import io
import json
import re
import shlex
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from observability_support import DEPLOY

from avtd_dist.cli import main

CLUSTER = DEPLOY / "ray" / "cluster.yaml"
RAYJOB = DEPLOY / "kuberay" / "rayjob-paper-dmc.yaml"
PODMONITOR = DEPLOY / "kuberay" / "podmonitor.yaml"


def load_all(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def test_every_manifest_parses() -> None:
    files = sorted(p for p in DEPLOY.rglob("*") if p.suffix in (".yml", ".yaml", ".json"))
    assert len(files) >= 8, files
    for path in files:
        docs = [json.loads(path.read_text())] if path.suffix == ".json" else load_all(path)
        assert docs and all(isinstance(d, dict) for d in docs), path


def dry_run(command: str) -> dict:
    """Runs the avtd-dist part of a shell command with --dry-run in this process; returns the resolved config."""
    words = shlex.split(command)
    words = words[words.index("avtd-dist") + 1:]
    assert words[0] == "train", command
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["train", "--dry-run", *words[1:]])
    assert code == 0, f"{command!r} exits {code}"
    return json.loads(out.getvalue())


def entrypoints() -> Iterator[tuple[str, str]]:
    """(where, command) for every avtd-dist invocation the deploy files give."""
    for name, command in yaml.safe_load(CLUSTER.read_text())["metadata"]["avtd_jobs"].items():
        yield f"cluster.yaml {name}", command
    for doc in load_all(RAYJOB):
        if doc["kind"] == "RayJob":
            yield "RayJob", doc["spec"]["entrypoint"]
    for line in (DEPLOY / "README.md").read_text().splitlines():
        if re.search(r"(^|\s)avtd-dist train\b", line):
            yield "README", line.split("#")[0]


def test_every_entrypoint_is_a_valid_invocation() -> None:
    found = list(entrypoints())
    assert {w.split()[0] for w, _ in found} == {"cluster.yaml", "RayJob", "README"}
    for where, command in found:
        config = dry_run(command)
        assert config["env"], where
    with contextlib.redirect_stderr(io.StringIO()):  # The check can fail: a bad field exits 2.
        assert main(["train", "--dry-run", "--preset", "paper-dmc", "--utd", "0"]) == 2


def test_ray_cluster_yaml_passes_rays_own_validation() -> None:
    from ray.autoscaler._private.util import prepare_config, validate_config

    raw = yaml.safe_load(CLUSTER.read_text())
    validate_config(prepare_config(copy.deepcopy(raw)))  # Ray's schema: unknown fields are errors.
    types = raw["available_node_types"]
    workers = {n: t["resources"] for n, t in types.items() if n != raw["head_node_type"]}
    assert any(r.get("GPU", 0) >= 1 for r in workers.values()), "no GPU worker type"
    assert any(r.get("CPU", 0) >= 1 and not r.get("GPU") for r in workers.values()), "no CPU worker type"
    starts = raw["head_start_ray_commands"] + raw["worker_start_ray_commands"]
    assert all("RAY_AUTH_MODE=token" in c for c in starts if "ray start" in c)
    broken = copy.deepcopy(raw)
    broken["avtd_jobs"] = broken.pop("metadata")  # Outside `metadata`, an unknown field.
    with pytest.raises(Exception, match="avtd_jobs"):
        validate_config(prepare_config(broken))

    # The service plans from the nodes alive at submission: a GPU job needs a GPU node already up.
    assert any(t.get("min_workers", 0) >= 1 for n, t in types.items() if workers.get(n, {}).get("GPU", 0) >= 1)
    # Ray's image of the project's Python (3.11) and of the Ray version that setup pins.
    images = [raw["docker"]["image"], *(t["docker"]["worker_image"] for t in types.values() if "docker" in t)]
    pinned = re.search(r'ray\[default\]==([\d.]+)', " ".join(raw["setup_commands"]))
    assert pinned and all(re.fullmatch(rf"rayproject/ray:{re.escape(pinned.group(1))}-py311-(cpu|gpu)", i)
                          for i in images), images
    assert {".venv", "runs", ".git"} <= set(raw["rsync_exclude"]) and raw["rsync_filter"] == [".gitignore"]
    # Every job writes its run directory on the shared file system mounted into every node's container.
    mounts = [o.split()[1].split(":")[1] for o in raw["docker"]["run_options"] if o.startswith("-v ")]
    for name, command in raw["metadata"]["avtd_jobs"].items():
        run_dir = dry_run(command)["run_dir"]
        assert any(run_dir.startswith(m.rstrip("/") + "/") for m in mounts), (name, run_dir, mounts)


def test_ray_up_readme_submits_with_token_auth() -> None:
    lines = (DEPLOY / "README.md").read_text().splitlines()
    submit = next(i for i, line in enumerate(lines) if line.startswith("ray job submit"))
    assert any(line.startswith("export RAY_AUTH_MODE=token") for line in lines[:submit])
    header = CLUSTER.read_text().split("cluster_name:")[0]
    assert header.index("export RAY_AUTH_MODE=token") < header.index("ray job submit")
    pinned = re.search(r'"ray\[default\]==(\d+)\.(\d+)\.\d+"', (DEPLOY.parent / "pyproject.toml").read_text())
    assert pinned and (int(pinned.group(1)), int(pinned.group(2))) >= (2, 52)  # RAY_AUTH_MODE=token


def test_rayjob_runs_paper_dmc_with_scrape_settings() -> None:
    docs = {d["kind"]: d for d in load_all(RAYJOB)}
    job = docs["RayJob"]
    assert job["apiVersion"] == "ray.io/v1"
    config = dry_run(job["spec"]["entrypoint"])
    assert (config["env"], config["utd"], config["steps"], config["backend"]) == ("dm_control/fish-swim-v0", 9,
                                                                                  1_000_000, "ray")
    assert config["service"]["metrics_host"] == "0.0.0.0"
    port = config["service"]["metrics_port"]
    cluster = job["spec"]["rayClusterSpec"]
    head = cluster["headGroupSpec"]["template"]
    assert head["metadata"]["annotations"]["prometheus.io/port"] == str(port)
    assert head["metadata"]["annotations"]["prometheus.io/scrape"] == "true"
    ports = {p["name"]: p["containerPort"] for p in head["spec"]["containers"][0]["ports"]}
    assert ports["avtd-metrics"] == port
    mount = head["spec"]["containers"][0]["volumeMounts"][0]["mountPath"]
    assert config["run_dir"].startswith(mount)  # The run directory survives the cluster.
    groups = {g["groupName"]: g["template"]["spec"]["containers"][0] for g in cluster["workerGroupSpecs"]}
    assert "nvidia.com/gpu" in groups["gpu"]["resources"]["limits"]
    assert "nvidia.com/gpu" not in groups["cpu"]["resources"]["limits"]
    # Token auth through the operator (it sets the Ray containers' env and authenticates its own calls);
    # the submitter's `ray job submit` carries the same Secret's token.
    assert cluster["authOptions"] == {"mode": "token", "secretName": "avtd-ray-auth"}
    for c in [head["spec"]["containers"][0], *groups.values()]:
        assert not {e["name"] for e in c.get("env", [])} & {"RAY_AUTH_MODE", "RAY_AUTH_TOKEN"}  # No second source.
    for c in job["spec"]["submitterPodTemplate"]["spec"]["containers"]:
        env = {e["name"]: e for e in c["env"]}
        assert env["RAY_AUTH_MODE"]["value"] == "token"
        assert env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]["name"] == "avtd-ray-auth"
    image_ray = re.search(r"rayproject/ray:([\d.]+)", (DEPLOY / "Dockerfile").read_text())
    assert image_ray and image_ray.group(1) == cluster["rayVersion"]
    # The SelectorActor may land on any pod: the PodMonitor selects head and worker pods, and every pod
    # declares the port the entrypoint serves on, carries the scrape annotations and mounts the shared
    # run directory at the same path, writable by the image's user (uid 1000).
    monitor = next(d for d in load_all(PODMONITOR) if d["metadata"]["name"] == "avtd-dist")
    labels = monitor["spec"]["selector"]["matchLabels"]
    assert monitor["spec"]["podMetricsEndpoints"][0]["port"] == "avtd-metrics"
    claim = docs["PersistentVolumeClaim"]
    assert claim["spec"]["accessModes"] == ["ReadWriteMany"]
    pods = [head, *(g["template"] for g in cluster["workerGroupSpecs"])]
    for pod in pods:
        assert labels.items() <= pod["metadata"]["labels"].items()
        assert pod["metadata"]["annotations"]["prometheus.io/port"] == str(port)
        c = pod["spec"]["containers"][0]
        assert {p["name"]: p["containerPort"] for p in c["ports"]}["avtd-metrics"] == port
        volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
        runs = [m for m in c["volumeMounts"] if m["mountPath"] == mount]
        assert runs and volumes[runs[0]["name"]]["persistentVolumeClaim"]["claimName"] == claim["metadata"]["name"]
        assert pod["spec"]["securityContext"]["fsGroup"] == 1000


def test_one_ray_version_everywhere_and_the_image_caches_its_dependencies() -> None:
    import ray

    root = DEPLOY.parent
    pinned = re.search(r'"ray\[default\]==([\d.]+)"', (root / "pyproject.toml").read_text()).group(1)  # type: ignore[union-attr]
    assert pinned == ray.__version__  # The version the tests ran with.
    job = next(d for d in load_all(RAYJOB) if d["kind"] == "RayJob")
    assert job["spec"]["rayClusterSpec"]["rayVersion"] == pinned
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    versions = set(re.findall(r"rayproject/ray:([\d.]+)-", dockerfile + CLUSTER.read_text() +
                              (DEPLOY / "README.md").read_text()))
    versions |= set(re.findall(r"ray\[default\]==([\d.]+)", CLUSTER.read_text() + (DEPLOY / "README.md").read_text()))
    assert versions == {pinned}
    # Dependencies are installed before the code is copied (a code change reuses that layer), with torch
    # pinned to the version the tests ran with; the build context leaves out what the image does not need.
    lines = [line for line in dockerfile.splitlines() if line and not line.startswith("#")]
    first_code = next(i for i, line in enumerate(lines) if line.startswith("COPY") and "avtd_dist" in line)
    deps = next(i for i, line in enumerate(lines) if "requirements.txt" in line and "pip install" in line)
    assert deps < first_code
    import torch

    assert f'"torch=={torch.__version__.split("+")[0]}"' in dockerfile
    ignored = (root / ".dockerignore").read_text().split()
    assert {".git", ".venv", "runs", "tests"} <= set(ignored)
    monitor = next(d for d in load_all(PODMONITOR) if d["metadata"]["name"] == "avtd-dist")
    assert monitor["metadata"]["labels"]["release"] == "kube-prometheus-stack"  # kube-prometheus-stack's selector.


def test_the_rayjob_uses_only_fields_and_values_kuberays_v1_api_defines() -> None:
    """The RayJob's keys against KubeRay's v1 types (field names, required fields, the auth mode's enum;
    kuberay_v1_fields.json says where they come from): an unknown or misspelt field fails here rather
    than in `kubectl apply`. The full CRD (its OpenAPI schema, the pod templates) is not checked."""
    api = json.loads((Path(__file__).parent / "kuberay_v1_fields.json").read_text())

    def check(obj: dict, kind: str, where: str) -> None:
        unknown = sorted(set(obj) - set(api[kind]["fields"]))
        assert not unknown, f"{where}: {unknown} are not fields of KubeRay's {kind}"
        missing = sorted(set(api[kind]["required"]) - set(obj))
        assert not missing, f"{where}: {kind} requires {missing}"

    job = {d["kind"]: d for d in load_all(RAYJOB)}["RayJob"]
    check(job, "RayJob", "RayJob")
    check(job["spec"], "RayJobSpec", "spec")
    cluster = job["spec"]["rayClusterSpec"]
    check(cluster, "RayClusterSpec", "spec.rayClusterSpec")
    check(cluster["headGroupSpec"], "HeadGroupSpec", "headGroupSpec")
    for i, group in enumerate(cluster["workerGroupSpecs"]):
        check(group, "WorkerGroupSpec", f"workerGroupSpecs[{i}]")
        assert 0 <= group["minReplicas"] <= group["replicas"] <= group["maxReplicas"], group["groupName"]
    assert len({g["groupName"] for g in cluster["workerGroupSpecs"]}) == len(cluster["workerGroupSpecs"])
    auth = cluster["authOptions"]
    check(auth, "AuthOptions", "authOptions")
    assert auth["mode"] in api["AuthOptions"]["mode"] and auth["mode"] == "token"
    # A field newer than KubeRay 1.5's types is named in the deploy README with the version it needs.
    readme = (DEPLOY / "README.md").read_text()
    for field in set(auth) & set(api["AuthOptions"]["added_after_1_5"]):
        assert f"authOptions.{field}" in readme, field
    for key in ("rayStartParams",):
        assert all(isinstance(v, str) for v in cluster["headGroupSpec"][key].values())  # map[string]string
        for group in cluster["workerGroupSpecs"]:
            assert all(isinstance(v, str) for v in group[key].values())

"""docker-compose.yml, the Dockerfile and docs/deploy.md agree with each other and with the CLI.

Docker itself is not needed: the compose file is parsed (YAML merge keys included), each service's
command is parsed by the real `tableside` argument parser, and the hardware configuration shown in
the deploy guide is loaded by the real settings loader.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from backend.cli import build_parser
from backend.settings import Settings

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def volume_targets(service: dict) -> dict[str, str]:
    out = {}
    for v in service.get("volumes", []):
        source, target = v.split(":")[:2]
        out[target] = source
    return out


def inside(path: str, mounts: dict[str, str]) -> bool:
    return any(path == m or path.startswith(m.rstrip("/") + "/") for m in mounts)


@pytest.mark.parametrize("name", ["tableside", "tableside-hardware"])
def test_each_service_runs_a_valid_serve_command_on_a_volume(compose, name):
    svc = compose["services"][name]
    args = build_parser().parse_args(svc["command"])
    assert args.command == "serve"
    assert args.host == "0.0.0.0", "inside a container the service must listen on all interfaces"
    mounts = volume_targets(svc)
    assert inside(args.db, mounts) and mounts[str(Path(args.db).parent)] in compose["volumes"], \
        "the database must be on the named volume, or it is lost with the container"
    published = {p.rsplit(":", 1)[-1] for p in svc["ports"]}
    assert {str(args.port), str(args.viz_port)} <= published
    # The health check asks the port the service listens on, at /api/health.
    check = " ".join(svc["healthcheck"]["test"])
    assert f"127.0.0.1:{args.port}/api/health" in check
    if args.config:
        assert inside(args.config, mounts), "the hardware configuration must be mounted"
    # viser has no login: it is published on loopback unless the operator opts in.
    viz = next(p for p in svc["ports"] if p.endswith(f":{args.viz_port}"))
    assert viz.startswith("${TABLESIDE_VIZ_PUBLISH:-127.0.0.1}:")


def test_only_the_hardware_service_maps_devices_and_it_has_every_device(compose):
    assert "devices" not in compose["services"]["tableside"], "the simulator must start on any machine"
    hw = compose["services"]["tableside-hardware"]
    assert hw["profiles"] == ["hardware"]
    targets = {d.rsplit(":", 1)[1] for d in hw["devices"]}
    for dev in ("rfid-left", "rfid-middle", "rfid-right", "wheels", "gyro", "head"):
        assert f"/dev/tableside/{dev}" in targets
    assert any(t.startswith("/dev/video") for t in targets)
    assert {"dialout", "video"} <= set(hw["group_add"])


def test_the_guides_hardware_config_loads_and_uses_only_mapped_devices(compose, tmp_path):
    guide = (ROOT / "docs" / "deploy.md").read_text()
    block = next(b for b in re.findall(r"```yaml\n(.*?)```", guide, re.S) if "robots:" in b)
    cfg = tmp_path / "hardware.yaml"
    cfg.write_text(block)
    settings = Settings.load(cfg)
    assert not settings.sim and len(settings.robots) == 1
    devices = settings.robots[0]["devices"]
    paths = [devices["rfid"][k] for k in ("left", "middle", "right")]
    paths += [devices[k]["url"] for k in ("wheels", "gyro", "head")]
    cam = devices["camera"]
    paths += [cam[k] for k in ("left", "right", "device") if k in cam]
    mapped = {d.rsplit(":", 1)[1] for d in compose["services"]["tableside-hardware"]["devices"]}
    assert set(paths) <= mapped, f"not mapped into the container: {set(paths) - mapped}"
    # The guide's variable table names every variable the compose file reads for a device.
    for d in compose["services"]["tableside-hardware"]["devices"]:
        var = re.match(r"\$\{(\w+):-", d).group(1)
        assert f"`{var}`" in guide


def test_the_dockerfile_copies_what_the_service_needs_and_checks_health():
    text = (ROOT / "Dockerfile").read_text()
    for folder in ("backend", "drivers", "frontend", "migrations"):
        assert re.search(rf"^COPY {folder} ", text, re.M), f"the image would lack {folder}/"
        assert (ROOT / folder).is_dir()
    assert "requirements.lock" in text, "the image must install the pinned versions"
    assert "HEALTHCHECK" in text and "/api/health" in text
    assert re.search(r"^USER (?!root)", text, re.M), "the service must not run as root"

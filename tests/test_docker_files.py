"""The files in docker/ against the installed flwr (no Docker engine needed).

Every compose command is parsed by the very argparse parser of the flwr binary that the
image runs, image tags match the installed flwr version, and every file a compose file
mounts or a Dockerfile copies exists (certificates and keys as `umeda deploy certs` makes
them). The images themselves are not built here.
"""

import io
import re
import shutil
import subprocess
import zipfile

import flwr
import pytest
import yaml
from flwr.common.config import parse_config_args
from flwr.supercore.cli.flower_superexec import _parse_args as superexec_parser
from flwr.superlink.cli.flower_superlink import _parse_args_run_superlink
from flwr.supernode.cli.flower_supernode import _parse_args_run_supernode

from tests.support import BIN, ROOT, app_dir
from umeda_flwr.deploy.certs import make_certificates, make_node_keys

DOCKER = ROOT / "docker"
COMPOSE_FILES = ["compose.yml", "compose.tls.yml", "edge.yml"]
EDGE_ENV = {"SUPERLINK": "link.example.lan:8000", "PARTITION_ID": "3", "NUM_PARTITIONS": "10"}
PARSERS = {
    "flwr/superlink": _parse_args_run_superlink,
    "flwr/supernode": _parse_args_run_supernode,
    "umeda-superexec": superexec_parser,
}


def _interpolate(text: str, env: dict[str, str]) -> str:
    """Compose-style ${VAR}, ${VAR:-default} and ${VAR:?message}."""

    def value(match: re.Match) -> str:
        name, op, arg = match.group(1), match.group(2), match.group(3)
        if name in env:
            return env[name]
        if op == ":-":
            return arg
        raise KeyError(f"${{{name}}} is not set")

    return re.sub(r"\$\{(\w+)(?:(:[-?])([^}]*))?\}", value, text)


def _compose(name: str) -> dict:
    return yaml.safe_load(_interpolate((DOCKER / name).read_text(), EDGE_ENV))


def _services():
    for name in COMPOSE_FILES:
        for service, spec in _compose(name)["services"].items():
            yield pytest.param(name, service, spec, id=f"{name}:{service}")


@pytest.mark.parametrize(("file", "service", "spec"), list(_services()))
def test_every_command_parses_with_the_installed_flwr(file, service, spec):
    image, _, tag = spec["image"].partition(":")
    if image.startswith("flwr/"):
        assert tag == flwr.__version__, f"{file}:{service} pins {tag}"
    args = [str(a) for a in spec["command"]]
    parsed = PARSERS[image]().parse_args(args)
    if image == "flwr/supernode":
        config = parse_config_args([parsed.node_config])
        assert isinstance(config["partition-id"], int)
        assert 0 <= config["partition-id"] < config["num-partitions"]
        assert parsed.isolation == "process" and parsed.host == "0.0.0.0"
    if image == "flwr/superlink":
        assert parsed.isolation == "process" and parsed.runtime_dependency_install is False


def test_superexecs_point_at_the_runtime_apis_of_their_own_services():
    for name in COMPOSE_FILES:
        services = _compose(name)["services"]
        for service, spec in services.items():
            if not spec["image"].startswith("umeda-superexec"):
                continue
            args = superexec_parser().parse_args([str(a) for a in spec["command"]])
            host, port = args.runtime_api_address.rsplit(":", 1)
            target = services[host]["command"]
            assert target[target.index("--port") + 1] == port, f"{name}:{service}"
            assert host in [str(d) for d in spec.get("depends_on", [])]


def test_tls_compose_is_secure_and_its_files_are_what_deploy_certs_makes(tmp_path):
    certs = tmp_path / "certs"
    make_certificates(certs, ["superlink"])
    make_node_keys(certs / "keys", 2)
    compose = _compose("compose.tls.yml")
    link = compose["services"]["superlink"]["command"]
    assert "--enable-supernode-auth" in link and "--insecure" not in link
    for service, spec in compose["services"].items():
        for volume in spec.get("volumes", []):
            source = volume.split(":")[0]
            assert source.startswith("./certs/"), volume
            assert (tmp_path / source).is_file(), f"{service} mounts {source}"
        if spec["image"].startswith("flwr/supernode"):
            assert "--auth-supernode-private-key" in spec["command"]


def test_dockerfile_builds_on_the_pinned_superexec_image_and_copies_existing_files():
    text = (DOCKER / "Dockerfile").read_text()
    assert f"ARG FLWR_VERSION={flwr.__version__}" in text
    assert "FROM flwr/superexec:${FLWR_VERSION}" in text
    assert "-c constraints.txt" in text
    for line in text.splitlines():
        if line.startswith("COPY"):
            for source in line.split()[2:-1]:
                assert (ROOT / source).exists(), source
    for name in COMPOSE_FILES:
        for spec in _compose(name)["services"].values():
            if "build" in spec:
                context = (DOCKER / spec["build"]["context"]).resolve()
                assert context == ROOT and (context / spec["build"]["dockerfile"]).is_file()


def test_edge_compose_needs_its_settings():
    with pytest.raises(KeyError, match="SUPERLINK"):
        _interpolate((DOCKER / "edge.yml").read_text(), {})


def _fab(app, out):
    """Build the FAB `flwr run` would ship for ``app``: member names, size, bytes."""
    proc = subprocess.run(
        [str(BIN / "flwr"), "build", "--app", str(app)],
        cwd=out,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (fab,) = out.glob("*.fab")
    return zipfile.ZipFile(fab).namelist(), fab.stat().st_size, fab.read_bytes()


def test_the_app_bundle_is_the_code_and_builds_from_the_images_files(tmp_path):
    # From the repository: the code only, not results/ (megabytes of run JSON once pushed
    # the bundle past Flower's 10 MB limit).
    (tmp_path / "repo").mkdir()
    names, size, fab = _fab(ROOT, tmp_path / "repo")
    assert "umeda_flwr/server_app.py" in names and "clients/client_app.py" in names
    assert not any(n.startswith(("results/", "docs/", "conf/", "tests/")) for n in names)
    assert size < 2_000_000
    # From what the Dockerfile copies (no results/, no tests/): it builds too.
    image = tmp_path / "image"
    image.mkdir()
    for name in ("pyproject.toml", "README.md", "constraints.txt"):
        shutil.copy(ROOT / name, image / name)
    for package in ("umeda_flwr", "clients", "strategies"):
        shutil.copytree(ROOT / package, image / package)
    (tmp_path / "out").mkdir()
    assert "strategies/private_sum.py" in _fab(image, tmp_path / "out")[0]
    # The tests' `flwr run` folder (tests.support.app_dir) bundles to the same FAB.
    (tmp_path / "tests-app").mkdir()
    copy = _fab(app_dir(), tmp_path / "tests-app")[2]
    assert copy == fab, _content_difference(fab, copy)


def _content_difference(fab: bytes, other: bytes) -> set[str]:
    """The lines of the two FABs' `.info/CONTENT` (path, sha256, size) that differ."""
    lines = [
        set(zipfile.ZipFile(io.BytesIO(f)).read(".info/CONTENT").decode().splitlines())
        for f in (fab, other)
    ]
    return lines[0] ^ lines[1]

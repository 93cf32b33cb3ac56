"""docker-compose.yml and Dockerfile, validated by parsing. (`make test-containers` runs them
for real: .ci/containers_test.py.)"""

import re
import shlex
from importlib.metadata import version

import yaml

from conftest import ROOT, scenario_dict
from viscover.tools.compose import (OWN_ROUTER_FILE, compose_yaml, interpolate, own_router_yaml,
                                    split_command)


def _load(env=None):
    """The compose file as compose sees it: ${VAR:-default} filled in from ``env``."""
    return interpolate(yaml.safe_load((ROOT / "docker-compose.yml").read_text()), env)


def test_compose_matches_generator():
    text = (ROOT / "docker-compose.yml").read_text()
    assert text.strip() == compose_yaml("scenarios/scene_b.json", 4).strip()
    assert (ROOT / OWN_ROUTER_FILE).read_text().strip() == own_router_yaml().strip()


def test_out_folder_and_router_port_come_from_the_environment():
    doc = _load({"VISCOVER_OUT": "/tmp/x", "VISCOVER_ROUTER_PORT": "17447"})
    assert doc["services"]["router"]["ports"] == ["17447:7447"]
    assert "/tmp/x:/out" in doc["services"]["worldsim"]["volumes"]
    doc = _load()
    assert doc["services"]["router"]["ports"] == ["7447:7447"]
    assert "./out:/out" in doc["services"]["agent0"]["volumes"]


def test_own_router_override_runs_viscover_router_from_the_project_image():
    from viscover.cli import build_parser

    over = yaml.safe_load((ROOT / OWN_ROUTER_FILE).read_text())
    router = over["services"]["router"]
    assert router["image"] == _load()["services"]["worldsim"]["image"] == "viscover:latest"
    cmd = split_command(router["command"])
    assert cmd[0] == "viscover"
    args = build_parser().parse_args(cmd[1:])
    assert args.command == "router" and args.listen == ["tcp/0.0.0.0:7447"]
    # the same, baked into a generated file instead of an override
    doc = yaml.safe_load(compose_yaml("scenarios/scene_b.json", 4, router_image="viscover:latest"))
    assert doc["services"]["router"]["command"] == router["command"]
    sec = yaml.safe_load(compose_yaml("scenarios/scene_b.json", 4, secure=True,
                                      router_image="viscover:latest"))
    args = build_parser().parse_args(sec["services"]["router"]["command"][1:])
    assert args.router_config == "/secure/router.json5" and args.listen == ["tls/0.0.0.0:7447"]


def test_compose_services_images_commands_env():
    doc = _load()
    services = doc["services"]
    n = len(scenario_dict("scene_b")["agents"])
    assert set(services) == {"router", "worldsim", *(f"agent{i}" for i in range(n))}
    router = services["router"]
    assert router["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    cmd = split_command(router["command"])
    assert "--no-multicast-scouting" in cmd
    assert any(re.fullmatch(r"tcp/0\.0\.0\.0:7447", a) for a in cmd)
    ids = set()
    for name, svc in services.items():
        if name == "router":
            continue
        assert svc["build"] == "." and svc["image"] == "viscover:latest"
        assert svc["environment"]["VISCOVER_CONNECT"] == "tcp/router:7447"
        assert "router" in svc["depends_on"]
        cmd = svc["command"]
        scen = cmd[cmd.index("--scenario") + 1]
        assert scen == "/app/scenarios/scene_b.json"
        assert "./scenarios:/app/scenarios:ro" in svc["volumes"]
        assert "./out:/out" in svc["volumes"]
        run = cmd[cmd.index("--run") + 1]
        assert run == "compose"
        if name == "worldsim":
            assert cmd[0] == "worldsim" and cmd[cmd.index("--record") + 1].startswith("/out/")
        else:
            assert cmd[0] == "agentd"
            ids.add(int(cmd[cmd.index("--id") + 1]))
    assert ids == set(range(n))


def test_commands_parse_with_the_real_parsers():
    from viscover.agentd.daemon import build_parser as agent_parser
    from viscover.worldsim.daemon import build_parser as world_parser

    doc = _load()
    for name, svc in doc["services"].items():
        if name == "router":
            continue
        parser = world_parser() if name == "worldsim" else agent_parser()
        args = parser.parse_args(svc["command"][1:])
        assert args.run == "compose"


def test_dockerfile_installs_the_project_with_console_scripts():
    text = (ROOT / "Dockerfile").read_text()
    lines = [l.strip() for l in text.splitlines() if l.strip() and not l.startswith("#")]
    # the base image is a build argument whose default is the official slim image
    assert re.fullmatch(r"ARG BASE=python:3\.1\d-slim", lines[0]), lines[0]
    assert lines[1] == "FROM ${BASE}"
    assert any(l.startswith("RUN pip install") and l.endswith(".") for l in lines)
    copied = {shlex.split(l)[1] for l in lines if l.startswith("COPY")}
    import tomllib

    # every folder a viscover.* package is mapped from is copied into the image
    dirs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    for pkg, folder in dirs.items():
        assert folder in copied, (pkg, folder)
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"agentd", "worldsim", "viscover"} <= set(scripts)


def test_secure_compose_mounts_configs_and_uses_tls():
    doc = yaml.safe_load(compose_yaml("scenarios/scene_b.json", 4, secure=True))
    router = doc["services"]["router"]
    assert router["command"][:2] == ["-c", "/secure/router.json5"]
    assert "tls/0.0.0.0:7447" in router["command"] and "./secure:/secure:ro" in router["volumes"]
    from viscover.agentd.daemon import build_parser as agent_parser

    for name, svc in doc["services"].items():
        if name == "router":
            continue
        assert svc["environment"]["VISCOVER_CONNECT"] == "tls/router:7447"
        cmd = svc["command"]
        assert cmd[cmd.index("--zenoh-config") + 1] == "/secure/client.json5"
        if name != "worldsim":
            assert agent_parser().parse_args(cmd[1:]).zenoh_config == "/secure/client.json5"


def test_daemons_fill_the_config_template_with_their_identity(tmp_path):
    import json

    from viscover.bus import client_config

    tpl = tmp_path / "client.json5"
    tpl.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "${ROLE}${ID}", "password": "pw-${ROLE}${ID}"}}}}))
    conf = client_config(["tcp/127.0.0.1:1"], config_file=str(tpl), role="agent", ident=3)
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "agent3"
    conf = client_config(["tcp/127.0.0.1:1"], config_file=str(tpl), role="world")
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "world"


def test_each_service_reads_its_own_key_file_from_a_secret(tmp_path):
    """No key on a command line: a compose secret per service, made by `viscover keys`."""
    from viscover.agentd.daemon import build_parser as agent_parser
    from viscover.cli import main
    from viscover.protocol.auth import load_keyring
    from viscover.worldsim.daemon import build_parser as world_parser

    doc = _load({"VISCOVER_KEYS": str(tmp_path / "keys")})
    assert main(["keys", "scenarios/scene_b.json", "--run", "compose", "--out",
                 str(tmp_path / "keys")]) == 0
    for name, svc in doc["services"].items():
        if name == "router":
            continue
        who = "world" if name == "worldsim" else name
        assert svc["secrets"] == [f"viscover_{who}"]
        parser = world_parser() if name == "worldsim" else agent_parser()
        args = parser.parse_args(split_command(svc["command"])[1:])
        assert args.key_file == f"/run/secrets/viscover_{who}" and not args.insecure
        file = doc["secrets"][f"viscover_{who}"]["file"]
        assert file == str(tmp_path / "keys" / f"{who}.json")
        ring = load_keyring(file, run=args.run, me="w" if who == "world" else args.id)
        assert ring.ids == 4
    assert "--insecure" in compose_yaml("scenarios/scene_b.json", 4, insecure=True)
    assert "secrets" not in yaml.safe_load(compose_yaml("scenarios/scene_b.json", 4, insecure=True))

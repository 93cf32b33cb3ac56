"""Authentication (usrpwd), TLS and an ACL through --router-config / --zenoh-config.

Certificates are generated here with openssl; everything runs on loopback."""

import json
import shutil
import subprocess
import time

import pytest
import zenoh

from viscover.bus import free_port, open_router
from conftest import ROOT, scenario_dict
from runtime_helpers import run

pytestmark = [pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl"),
              pytest.mark.integration]  # starts routers and processes

N = 5  # scene_a_convex


def _certs(d):
    def sh(*args):
        subprocess.run(args, cwd=d, check=True, capture_output=True, timeout=60)

    sh("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key",
       "-out", "ca.pem", "-days", "2", "-subj", "/CN=viscover-test-ca")
    sh("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out",
       "router.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    sh("openssl", "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
       "-CAcreateserial", "-out", "router.pem", "-days", "2", "-extfile", "ext.cnf")


def _acl():
    rules = [{"id": "read", "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                                          "query", "liveliness_query"],
              "flows": ["ingress"], "permission": "allow", "key_exprs": ["viscover/**"]},
             {"id": "deliver", "messages": ["put", "delete", "query", "reply", "declare_subscriber",
                                            "declare_queryable", "liveliness_token",
                                            "liveliness_query", "declare_liveliness_subscriber"],
              "flows": ["egress"], "permission": "allow", "key_exprs": ["viscover/**"]},
             {"id": "world", "messages": ["put", "delete", "liveliness_token", "declare_queryable",
                                          "reply"],
              "flows": ["ingress"], "permission": "allow", "key_exprs": ["viscover/**"]}]
    subjects = [{"id": "everyone"}, {"id": "world", "usernames": ["world"]}]
    policies = [{"rules": ["read", "deliver"], "subjects": ["everyone"]},
                {"rules": ["world"], "subjects": ["world"]}]
    for i in range(N):
        rules.append({"id": f"own{i}", "messages": ["put", "delete"], "flows": ["ingress"],
                      "permission": "allow",
                      "key_exprs": [f"viscover/*/pos/*/{i}", f"viscover/*/cmd/{i}",
                                    f"viscover/*/stats/{i}", f"viscover/*/disc/{i}"]})
        rules.append({"id": f"tile{i}", "messages": ["declare_queryable", "reply"],
                      "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"viscover/*/tile/*/*/{i}"]})
        rules.append({"id": f"live{i}", "messages": ["liveliness_token"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": [f"viscover/*/alive/agent/{i}"]})
        subjects.append({"id": f"agent{i}", "usernames": [f"agent{i}"]})
        policies.append({"rules": [f"own{i}", f"tile{i}", f"live{i}"], "subjects": [f"agent{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    d = tmp_path_factory.mktemp("sec")
    _certs(d)
    users = [f"agent{i}" for i in range(N)] + ["world", "observer", "intruder"]
    (d / "users.txt").write_text("".join(f"{u}:pw-{u}\n" for u in users))
    router = {"transport": {"link": {"tls": {"listen_private_key": str(d / "router.key"),
                                             "listen_certificate": str(d / "router.pem")}},
                            "auth": {"usrpwd": {"dictionary_file": str(d / "users.txt")}}},
              "access_control": _acl()}
    (d / "router.json5").write_text(json.dumps(router))
    client = {"transport": {"link": {"tls": {"root_ca_certificate": str(d / "ca.pem")}},
                            "auth": {"usrpwd": {"user": "${ROLE}${ID}",
                                                "password": "pw-${ROLE}${ID}"}}}}
    (d / "client.json5").write_text(json.dumps(client))
    return d


def _client(d, user, password, endpoint):
    from viscover.bus import client_config

    conf = client_config([endpoint], config_file=str(d / "client.json5"))
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def test_normal_run_with_auth_tls_and_acl(secure, tmp_path):
    s, log = run(tmp_path, ROOT / "scenarios" / "scene_a_convex.json", name="sec", steps=40,
                 zenoh_config=str(secure / "client.json5"),
                 router_config=str(secure / "router.json5"), listen_scheme="tls")
    assert s["ticks"] == 40 and s["violations"] == 0
    assert all(c == 0 for c in s["agent_exits"].values())
    cmds = [r for r in log.by_kind("cmd")]
    assert len(cmds) == 41 * N and all(r.json()["certified"] for r in cmds)


def test_wrong_credentials_are_refused(secure):
    with open_router(config_file=str(secure / "router.json5"), scheme="tls") as (ep, _):
        with pytest.raises(zenoh.ZError):
            zenoh.open(_client(secure, "agent1", "not-the-password", ep)).close()
        with pytest.raises(zenoh.ZError):
            zenoh.open(_client(secure, "nobody", "pw-nobody", ep)).close()
        with zenoh.open(_client(secure, "agent1", "pw-agent1", ep)):
            pass  # the right one gets in


def test_acl_stops_an_agent_publishing_as_another(secure):
    with open_router(config_file=str(secure / "router.json5"), scheme="tls") as (ep, _):
        with zenoh.open(_client(secure, "observer", "pw-observer", ep)) as obs, \
                zenoh.open(_client(secure, "agent1", "pw-agent1", ep)) as a1:
            got = []
            sub = obs.declare_subscriber("viscover/run/**", lambda s: got.append(
                (str(s.key_expr), s.payload.to_bytes())))
            own = a1.declare_publisher("viscover/run/pos/2/1")
            spoof = a1.declare_publisher("viscover/run/pos/2/0")
            world = a1.declare_publisher("viscover/run/state/1")
            deadline = time.monotonic() + 10
            while not own.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            for _ in range(3):
                own.put(b"{}")
                spoof.put(b"{}")
                world.put(b"{}")
            own.put(b"last")  # after the spoofed ones on the same session: FIFO
            while (("viscover/run/pos/2/1", b"last") not in got and
                   time.monotonic() < deadline):
                time.sleep(0.01)
            sub.undeclare()
            got = [k for k, _ in got]
    assert "viscover/run/pos/2/1" in got
    assert "viscover/run/pos/2/0" not in got and "viscover/run/state/1" not in got

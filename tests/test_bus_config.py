"""Client and router configurations built by bus.config (no network)."""

import json

from viscover.bus.config import RECONNECT, client_config, router_config


def test_shared_memory_is_off_unless_a_config_file_asks_for_it(tmp_path):
    # measured: a process that maps a zenoh shared-memory pool grows by ~27 MB at once
    assert client_config(["tcp/127.0.0.1:7447"]).get_json("transport/shared_memory/enabled") == "false"
    assert router_config(["tcp/127.0.0.1:7447"]).get_json("transport/shared_memory/enabled") == "false"
    own = tmp_path / "c.json5"
    own.write_text(json.dumps({"transport": {"shared_memory": {"enabled": True}}}))
    assert client_config([], config_file=str(own)).get_json("transport/shared_memory/enabled") == "true"


def test_clients_retry_fast_after_the_router_goes_unless_configured(tmp_path):
    got = json.loads(client_config(["tcp/127.0.0.1:7447"]).get_json("connect/retry"))
    assert got["period_init_ms"] == RECONNECT["period_init_ms"]
    assert got["period_max_ms"] == RECONNECT["period_max_ms"]
    own = tmp_path / "c.json5"
    own.write_text(json.dumps({"connect": {"retry": {"period_init_ms": 5000}}}))
    got = json.loads(client_config([], config_file=str(own)).get_json("connect/retry"))
    assert got["period_init_ms"] == 5000


def test_a_comment_about_shared_memory_does_not_keep_it_on(tmp_path):
    own = tmp_path / "c.json5"
    own.write_text('{\n  // shared_memory: {enabled: true} would map a /dev/shm pool\n'
                   '  /* shared_memory: {} */ connect: {endpoints: ["tcp/127.0.0.1:7447"]},\n'
                   '  metadata: {note: "tcp//x"},\n}\n')
    assert client_config([], config_file=str(own)).get_json("transport/shared_memory/enabled") == "false"
    own.write_text('{transport: {shared_memory: {mode: "lazy"}}}')  # configured: zenoh's own
    assert client_config([], config_file=str(own)).get_json("transport/shared_memory/enabled") == "true"

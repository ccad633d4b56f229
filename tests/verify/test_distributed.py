"""The Ray backend of ``shieldkit verify`` (``verify.distributed``): address parsing, the
reachability check that refuses a dead cluster with one line before Ray tries for minutes, a
missing Ray, and (slow) the sharded checks giving the local results."""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shieldkit.cli import main
from shieldkit.envs.gridworld import Layout
from shieldkit.errors import ShieldkitError
from shieldkit.verify.distributed import _host_port, check_reachable, ray_session
from shieldkit.verify.streaming import StreamOptions, verify_streaming
from tests.helpers import RULE_FILE, one_line, planted_table, random_table

SMALL = Layout.parse("....\n.#..\n0.1.\n..2.\n", "small")
HOSTS = st.from_regex(r"[a-z][a-z0-9.-]{0,20}", fullmatch=True)


def _allow_all_isr(tmp_path: Path) -> Path:
    """A table shield file for ISR (K = 2) that allows every action in every state."""
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"format": "shieldkit.table/1", "env": "gridworld",
                                "layout": "isr", "agents": 2, "default": "all", "states": []}))  # fmt: skip
    return path


def _closed_port() -> int:
    """A local TCP port that nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


@given(HOSTS, st.integers(0, 65535), st.sampled_from(["", "ray://", "  "]))
def test_every_host_and_port_parses_back_with_or_without_the_ray_scheme(
    host: str, port: int, prefix: str
) -> None:
    assert _host_port(f"{prefix}{host}:{port}") == (host, port)


def test_an_ipv6_address_in_brackets_parses_to_its_host() -> None:
    assert _host_port("[::1]:6379") == ("::1", 6379)


@pytest.mark.parametrize("address", ["auto", "local", "", "  auto "])
def test_auto_and_local_need_no_connection(address: str) -> None:
    assert _host_port(address) is None
    check_reachable(address, timeout=0.01)


@pytest.mark.parametrize("address", ["head", "head:", ":6379", "head:port", "ray://head", "h:-1"])
def test_an_address_without_host_and_port_is_one_shieldkit_error(address: str) -> None:
    with pytest.raises(ShieldkitError, match="expected HOST:PORT, ray://HOST:PORT or auto"):
        _host_port(address)


def test_a_listening_address_is_reachable() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        check_reachable(f"127.0.0.1:{server.getsockname()[1]}", timeout=2.0)


def test_a_closed_port_is_unreachable_with_one_line_naming_the_address() -> None:
    address = f"ray://127.0.0.1:{_closed_port()}"
    with pytest.raises(ShieldkitError) as info:
        check_reachable(address, timeout=2.0)
    message = str(info.value)
    assert f"cannot reach the Ray cluster at {address}" in message and "\n" not in message


def test_without_ray_installed_the_session_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ShieldkitError, match=r"pip install 'shieldkit\[ray\]'"):
        with ray_session(None):
            pass


def test_an_unreachable_ray_address_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _allow_all_isr(tmp_path)
    assert main(["verify", str(path), "--backend", "ray", "--address", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "cannot reach the Ray cluster at 127.0.0.1:1" in err and err.count("\n") == 1


def test_an_unreachable_ray_address_for_the_compositional_check_is_exit_two(
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = ["verify", str(RULE_FILE), "--layout", "isr", "--backend", "ray"]
    assert main([*args, "--address", "127.0.0.1:1"]) == 2
    assert "cannot reach the Ray cluster at 127.0.0.1:1" in one_line(capsys)


def test_a_malformed_ray_address_is_exit_two_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _allow_all_isr(tmp_path)
    assert main(["verify", str(path), "--backend", "ray", "--address", "head"]) == 2
    assert "expected HOST:PORT" in one_line(capsys)


@pytest.mark.ray
@pytest.mark.slow
def test_ray_with_two_local_workers_gives_the_local_result() -> None:
    pytest.importorskip("ray")
    from shieldkit.verify.distributed import ray_runner

    shield = random_table(SMALL, 3, seed=6)
    local = verify_streaming(shield, StreamOptions(chunk_size=200, max_listed=50))
    sharded = verify_streaming(
        shield,
        StreamOptions(chunk_size=200, max_listed=50, backend="ray"),
        runner=ray_runner(None, num_cpus=2),
    )
    a, b = local.to_json(), sharded.to_json()
    a["seconds"] = b["seconds"] = 0
    assert a == b and sharded.extra["chunks"] > 2


@pytest.mark.ray
@pytest.mark.slow
def test_the_compositional_check_over_ray_gives_the_local_json_field_for_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("ray")
    path = tmp_path / "planted.json"
    planted_table().save(path)
    base = ["verify", str(path), "--layout", "isr", "--chunk-size", "16"]
    assert main([*base, "--json", str(tmp_path / "local.json")]) == 1
    assert main([*base, "--backend", "ray", "--json", str(tmp_path / "ray.json")]) == 1
    assert "chunks, backend ray" in capsys.readouterr().out
    local, sharded = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("local", "ray"))
    assert local["constraint1"]["count"] > 0 and local["triples"] > 16
    local["seconds"] = sharded["seconds"] = 0
    assert local == sharded

"""fleet/keys.py and swarm_wire/tls.py: the fleet's certificates are made with `cryptography` and every
unusable one is named with its fix before Zenoh sees it; the router's access control and its refusal
log (fleet/router.py); what may listen beyond loopback (pure logic, no sockets)."""

from __future__ import annotations

import datetime
import shutil
from pathlib import Path

import pytest

from fleet.keys import FleetLayout, make_keys, parse_range
from fleet.router import RefusalLog, fleet_access_control
from simulator.cli import mavlink_exposure
from swarm_wire.tls import TlsError, companion_identity, load_identity
from swarm_wire.zenoh_session import loopback_endpoint, zenoh_exposure

NOW = datetime.datetime(2026, 12, 24, 12, 0, tzinfo=datetime.UTC)


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys")
    make_keys(d, "f1", [(0, 4), (5, 9)], ["10.77.0.2", "router.lab"], days=30, now=NOW)
    return d


def test_every_part_gets_a_usable_identity(keys: Path) -> None:
    for name in ("router", "sim", "gcs", "drones-0-4", "drones-5-9"):
        files = load_identity(keys, name, now=NOW)
        assert Path(files.cert).name == f"{name}.pem" and Path(files.ca).name == "ca.pem"
    assert (keys / "ca.key").stat().st_mode & 0o077 == 0 and (keys / "sim.key").stat().st_mode & 0o077 == 0
    assert FleetLayout.read(keys) == FleetLayout("f1", {"drones-0-4": (0, 4), "drones-5-9": (5, 9)})
    assert companion_identity(keys, [5, 6, 7]) == "drones-5-9"
    with pytest.raises(TlsError, match="covers drones 3-6"):
        companion_identity(keys, [3, 4, 5, 6])


@pytest.mark.parametrize(("when", "what"), [
    (NOW + datetime.timedelta(days=31), "expired on"),
    (NOW - datetime.timedelta(hours=5), "clock hours off"),
])
def test_an_expired_or_not_yet_valid_certificate_is_named(keys: Path, when: datetime.datetime, what: str) -> None:
    with pytest.raises(TlsError, match=what):
        load_identity(keys, "sim", now=when)


def test_a_certificate_of_another_fleet_a_wrong_key_or_a_missing_file(keys: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    make_keys(other, "f1", [(0, 4)], [], now=NOW)
    mixed = tmp_path / "mixed"
    shutil.copytree(keys, mixed)
    shutil.copy(other / "sim.pem", mixed / "sim.pem")
    with pytest.raises(TlsError, match="not (issued|signed) by the fleet CA"):  # same fleet name, another CA
        load_identity(mixed, "sim", now=NOW)
    shutil.copy(keys / "sim.pem", mixed / "sim.pem")
    shutil.copy(keys / "gcs.key", mixed / "sim.key")
    with pytest.raises(TlsError, match="is not the key of"):
        load_identity(mixed, "sim", now=NOW)
    shutil.copy(keys / "gcs.pem", mixed / "sim.pem")
    shutil.copy(keys / "gcs.key", mixed / "sim.key")
    with pytest.raises(TlsError, match="names 'gcs', not 'sim'"):
        load_identity(mixed, "sim", now=NOW)
    (mixed / "sim.key").unlink()
    with pytest.raises(TlsError, match="sim.key is missing"):
        load_identity(mixed, "sim", now=NOW)


def test_bad_layouts_and_ranges(tmp_path: Path) -> None:
    assert parse_range("0-4") == (0, 4) and parse_range("7") == (7, 7)
    for bad in ("4-0", "a-b", "-1"):
        with pytest.raises(ValueError, match="bad drone range"):
            parse_range(bad)
    with pytest.raises(ValueError, match="overlap"):
        make_keys(tmp_path / "k", "f1", [(0, 4), (4, 9)], [])
    (tmp_path / "fleet.json").write_text('{"v": 1, "fleet": "f1"}')
    with pytest.raises(ValueError, match="not a fleet layout"):
        FleetLayout.read(tmp_path)


def test_access_control_gives_each_part_only_its_own_keys() -> None:
    acl = fleet_access_control(FleetLayout("f1", {"drones-0-1": (0, 1), "drones-2-3": (2, 3)}))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert set(rules["drones-2-3-speaks"]["key_exprs"]) == {
        "swarm/f1/drone/2/**", "swarm/f1/host/2/**", "swarm/f1/drone/3/**", "swarm/f1/host/3/**"}
    assert rules["drones-2-3-speaks"]["flows"] == ["ingress"]
    assert "swarm/f1/truth" in rules["sim-speaks"]["key_exprs"]
    assert set(rules["gcs-speaks"]["key_exprs"]) == {"swarm/f1/mission", "swarm/f1/sim/clock"}
    speakers = {p["subjects"][0]: p["rules"] for p in acl["policies"] if p["subjects"] != ["fleet"]}
    assert speakers == {"sim": ["sim-speaks"], "gcs": ["gcs-speaks"], "drones-0-1": ["drones-0-1-speaks"],
                        "drones-2-3": ["drones-2-3-speaks"]}


def test_refusal_log_counts_refusals_and_swallows_the_rest() -> None:
    lines: list[str] = []
    r = RefusalLog(lines.append)
    acl = ("2026 TRACE rx-0 ThreadId(08) \x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m: 23a on "
           "Interface(lo)+CertCommonName(drones-4-7)+Transport(Tls)+23a is unauthorized to Put (ingress) on "
           "swarm/f1/truth")
    assert r.line(acl) and r.line(acl)
    assert r.line("x zenoh::net::routing::interceptor::access_control: Using cached result: 1 is authorized to Put")
    assert r.line("2026  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: received fatal alert: UnknownCA. Hint: x")
    assert not r.line("some other log line")
    assert r.counts[("drones-4-7", "Put", "on swarm/f1/truth")] == 2
    assert lines[0] == "fleet router: refused 1 Put(s) from drones-4-7 on swarm/f1/truth (1 so far)"
    assert len(lines) == 2  # the second Put within the second waits for the next summary
    assert "TLS connection(s) from peers without a fleet certificate (received fatal alert: UnknownCA)" in lines[1]


def test_what_may_listen_beyond_loopback() -> None:
    assert loopback_endpoint("tcp/127.0.0.1:7447") and loopback_endpoint("tcp/[::1]:7447")
    assert not loopback_endpoint("tcp/0.0.0.0:7447") and not loopback_endpoint("tls/10.0.0.2:7447")
    assert zenoh_exposure(["tcp/127.0.0.1:7447"], [], None, False) is None
    assert "refusing to listen on tcp/0.0.0.0:7447" in zenoh_exposure(["tcp/0.0.0.0:7447"], [], None, False)
    assert zenoh_exposure(["tcp/0.0.0.0:7447"], [], None, True) is None
    assert "--zenoh-tls" in zenoh_exposure([], ["tls/10.0.0.2:7447"], None, False)
    assert zenoh_exposure(["tls/0.0.0.0:7447"], [], "/keys", False) is None
    assert mavlink_exposure("127.0.0.1", False, False) is None
    assert "--signing-key" in mavlink_exposure("0.0.0.0", False, False)
    assert mavlink_exposure("0.0.0.0", True, False) is None and mavlink_exposure("0.0.0.0", False, True) is None

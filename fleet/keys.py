"""`fleet keys --out DIR`: a fleet's certificates for Zenoh TLS with mutual authentication.

One EC P-256 CA for the fleet and one certificate per part, all signed by it (the `cryptography`
library): `router` (its subject alternative names are the addresses the others connect to),
`sim`, `gcs`, and `drones-A-B` for each companion computer (the drones it hosts; every `fleet
host` there presents it). `fleet.json` records the fleet name and which drones each companion
certificate speaks for: the router builds its access control from it (fleet/router.py). The CA key
`ca.key` is written too, with mode 0600: keep it off the fleet's machines; each machine needs
`ca.pem` and its own pair only (docs/deploy.md).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path

from swarm_wire.codec import check_fleet_name
from swarm_wire.tls import CA_CERT, FLEET_LAYOUT, companion_name

DEFAULT_DAYS = 365
PARTS = ("router", "sim", "gcs")


@dataclass(frozen=True)
class FleetLayout:
    """Who speaks for which drones: the fleet name and each companion certificate's drone range."""

    fleet: str
    companions: dict[str, tuple[int, int]]  # certificate name -> (first, last) drone

    def to_json(self) -> str:
        return json.dumps({"v": 1, "fleet": self.fleet,
                           "companions": {k: list(v) for k, v in sorted(self.companions.items())}}, indent=2) + "\n"

    @classmethod
    def read(cls, tls_dir: str | Path) -> FleetLayout:
        path = Path(tls_dir) / FLEET_LAYOUT
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            if d.get("v") != 1:
                raise ValueError(f"version {d.get('v')!r}, expected 1")
            comps = {str(k): (int(v[0]), int(v[1])) for k, v in d["companions"].items()}
            return cls(check_fleet_name(str(d["fleet"])), comps)
        except OSError as exc:
            raise ValueError(f"{path}: cannot read the fleet layout ({exc.strerror}); `fleet keys` writes it") from None
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"{path}: not a fleet layout `fleet keys` wrote ({exc})") from None


def parse_range(text: str) -> tuple[int, int]:
    """'0-4' or '7' -> (first, last)."""
    a, _, b = text.strip().partition("-")
    try:
        lo, hi = int(a), int(b) if b else int(a)
    except ValueError:
        raise ValueError(f"bad drone range {text!r}: use e.g. 0-4 or 7") from None
    if lo < 0 or hi < lo:
        raise ValueError(f"bad drone range {text!r}: use e.g. 0-4 or 7")
    return lo, hi


def _san(addresses: list[str]) -> list:
    from cryptography import x509

    out: list = []
    for a in dict.fromkeys(["127.0.0.1", "localhost", *addresses]):
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            out.append(x509.DNSName(a))
    return out


def make_keys(out: str | Path, fleet: str, companions: list[tuple[int, int]], router_addresses: list[str],
              days: int = DEFAULT_DAYS, now: datetime.datetime | None = None) -> FleetLayout:
    """Write the CA, every part's certificate and key, and fleet.json into out; returns the layout."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    check_fleet_name(fleet)
    ranges = sorted(set(companions))
    for (a0, a1), (b0, _b1) in zip(ranges, ranges[1:], strict=False):
        if b0 <= a1:
            raise ValueError(f"companion ranges {a0}-{a1} and {b0}-... overlap: each drone has one companion computer")
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    now = now or datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=10), now + datetime.timedelta(days=days)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"swarm-sitl fleet {fleet}"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write(stem: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        kp = d / f"{stem}.key"
        kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()))
        os.chmod(kp, 0o600)
        (d / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"{fleet} fleet CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    write(CA_CERT.removesuffix(".pem"), ca_key, ca)
    layout = FleetLayout(fleet, {companion_name(a, b): (a, b) for a, b in ranges})
    for cn in [*PARTS, *layout.companions]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(_san(router_addresses if cn == "router" else [])),
                               critical=False)
                .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                      x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        write(cn, key, cert)
    (d / FLEET_LAYOUT).write_text(layout.to_json(), encoding="utf-8")
    return layout

"""A fleet's TLS identities for Zenoh: which files a part presents, checked before Zenoh sees them.

`fleet keys --out DIR` (fleet/keys.py) writes one directory: the fleet CA (`ca.pem`; its key
`ca.key` stays with whoever made the keys), one certificate and key per part (`NAME.pem`,
`NAME.key`; the certificate's common name is NAME) and `fleet.json`, the layout the router's
access control is built from. Names: `router`, `sim`, `gcs`, and `drones-A-B` for the companion
computer that hosts drones A..B (every `fleet host` there presents it).

Zenoh's own failure for a bad certificate is a connect timeout that names neither the
certificate nor the CA, so every part checks its identity here first (present, signed by the
fleet CA, valid now, the key belongs to the certificate) and says in one line what is wrong and
what to do. Uses the `cryptography` library; no hand-written crypto.
"""

from __future__ import annotations

import datetime
import re
from dataclasses import dataclass
from pathlib import Path

FLEET_LAYOUT = "fleet.json"
CA_CERT = "ca.pem"
_DRONES_NAME = re.compile(r"^drones-(\d+)-(\d+)$")


class TlsError(ValueError):
    """A TLS identity that cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class TlsFiles:
    """The files Zenoh reads: the fleet CA, this part's certificate and its private key (paths)."""

    ca: str
    cert: str
    key: str


def companion_name(first: int, last: int) -> str:
    return f"drones-{first}-{last}"


def companion_range(name: str) -> tuple[int, int] | None:
    m = _DRONES_NAME.match(name)
    return (int(m.group(1)), int(m.group(2))) if m else None


def companion_identity(tls_dir: str | Path, drone_ids: list[int]) -> str:
    """The name of the companion certificate in tls_dir that covers every one of drone_ids."""
    d = Path(tls_dir)
    names = sorted(p.stem for p in d.glob("drones-*.pem"))
    for name in names:
        r = companion_range(name)
        if r is not None and all(r[0] <= i <= r[1] for i in drone_ids):
            return name
    lo, hi = min(drone_ids), max(drone_ids)
    have = ", ".join(names) or "none"
    raise TlsError(f"no companion certificate in {d} covers drones {lo}-{hi} (have: {have}); make one with "
                   f"`fleet keys --out DIR --companions {lo}-{hi}`")


def load_identity(tls_dir: str | Path, name: str, now: datetime.datetime | None = None) -> TlsFiles:
    """The checked files of identity `name` in tls_dir (TlsError with the fix when one is unusable)."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    d = Path(tls_dir)
    ca_p, cert_p, key_p = d / CA_CERT, d / f"{name}.pem", d / f"{name}.key"
    for p in (ca_p, cert_p, key_p):
        if not p.is_file():
            raise TlsError(f"{p} is missing: give --zenoh-tls the directory `fleet keys` wrote (with {CA_CERT}, "
                           f"{name}.pem and {name}.key)")
    try:
        ca = x509.load_pem_x509_certificate(ca_p.read_bytes())
        cert = x509.load_pem_x509_certificate(cert_p.read_bytes())
        key = serialization.load_pem_private_key(key_p.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise TlsError(f"cannot read the TLS files in {d}: {exc}") from None
    if cert.issuer != ca.subject:
        raise TlsError(f"{cert_p} was not issued by the fleet CA {ca_p} (a certificate of another fleet?): make the "
                       "fleet's keys in one `fleet keys` run")
    pub = ca.public_key()
    try:
        if not isinstance(pub, ec.EllipticCurvePublicKey) or cert.signature_hash_algorithm is None:
            raise InvalidSignature
        pub.verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    except InvalidSignature:
        raise TlsError(f"{cert_p} is not signed by the fleet CA {ca_p} (a certificate of another fleet?)") from None
    now = now or datetime.datetime.now(datetime.UTC)
    for what, c, path in (("the fleet CA", ca, ca_p), (name, cert, cert_p)):
        if now < c.not_valid_before_utc:
            raise TlsError(f"{path} ({what}) is not valid before {c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC and this "
                           f"host's clock reads {now:%Y-%m-%d %H:%M} UTC: is its clock hours off? (set it, e.g. NTP)")
        if now > c.not_valid_after_utc:
            raise TlsError(f"{path} ({what}) expired on {c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC: make new keys with "
                           "`fleet keys` (or check this host's clock)")
    if key.public_key().public_numbers() != cert.public_key().public_numbers():  # type: ignore[union-attr]
        raise TlsError(f"{key_p} is not the key of {cert_p}")
    common = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)
    if not common or common[0].value != name:
        raise TlsError(f"{cert_p} names {common[0].value if common else 'nobody'!r}, not {name!r}")
    return TlsFiles(str(ca_p), str(cert_p), str(key_p))

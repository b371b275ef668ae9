"""The fleet's certificates on disk (``ubswarm certs``), made with the ``cryptography`` package.

A PKI directory holds::

    ca.pem  ca.key            the fleet CA (the key signs; keep it off the robots)
    <id>.pem  <id>.key        one certificate per identity (see .identity), CN <id>.<swarm>
    acl.json5                 the access-control policy derived from the fleet file, to read
    pki.json                  the swarm and fleet it was made for, each identity's role and robots
                              (what every --secure process derives the policy from)

Keys are EC P-256 (fast to make, accepted by rustls), written 0600.  Each
leaf certificate serves both ends of a link (server and client auth): a Zenoh
peer listens and dials.  Its subject alternative names are ``<id>.<swarm>``,
``<id>``, ``localhost``, ``127.0.0.1``, ``::1`` and whatever ``--san`` adds.
Making a PKI again keeps the CA and every certificate that is still right
(signed by this CA, same CN, every requested name present) and makes only
what is missing.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..keys import check_name
from .acl import acl_policy, to_json5
from .identity import Identity, common_name
from .tls import TlsSettings

__all__ = ["Pki", "CertReport", "make_pki", "load_pki", "secure_settings", "write_bundle", "BASE_SANS", "CA_FILE",
           "ACL_FILE", "MANIFEST"]

CA_FILE = "ca.pem"
CA_KEY = "ca.key"
ACL_FILE = "acl.json5"
MANIFEST = "pki.json"
BASE_SANS = ("localhost", "127.0.0.1", "::1")
CA_DAYS = 3650
LEAF_DAYS = 825


@dataclass(frozen=True, slots=True)
class Pki:
    """A PKI directory, read: where each identity's files are."""

    dir: Path
    swarm: str
    fleet: str
    identities: tuple[Identity, ...]

    @property
    def ca(self) -> Path:
        return self.dir / CA_FILE

    @property
    def acl_file(self) -> Path:
        return self.dir / ACL_FILE

    def cert(self, ident: str) -> Path:
        return self.dir / f"{ident}.pem"

    def key(self, ident: str) -> Path:
        return self.dir / f"{ident}.key"

    def acl(self) -> dict[str, Any]:
        return acl_policy(self.swarm, self.identities)

    def identity(self, ident: str) -> Identity:
        for i in self.identities:
            if i.id == ident:
                return i
        raise ConfigError(f"no identity {ident!r} in this PKI; known: {', '.join(i.id for i in self.identities)}",
                          file=str(self.dir))

    def tls(self, ident: str, *, acl: bool = True, harness: bool = False) -> TlsSettings:
        """The settings a session running as ``ident`` opens with.

        ``acl=False``: TLS only; ``harness``: the policy plus the simulator's barrier keys (acl.acl_policy).
        """
        role = self.identity(ident).role
        policy = acl_policy(self.swarm, self.identities, harness=harness)
        return TlsSettings(str(self.ca), str(self.cert(ident)), str(self.key(ident)), ident, role,
                           json.dumps(policy) if acl else None)


@dataclass
class CertReport:
    dir: Path
    created: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)
    reissued: list[str] = field(default_factory=list)
    ca_created: bool = False


def _crypto() -> Any:
    from cryptography import x509  # lazy: only `ubswarm certs` needs it

    return x509


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` readable by its owner only (created 0600, never briefly wider)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _new_key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization as ser

    return key.private_bytes(ser.Encoding.PEM, ser.PrivateFormat.PKCS8, ser.NoEncryption())


def _cert_pem(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization as ser

    return cert.public_bytes(ser.Encoding.PEM)


def _name(cn: str, fleet: str) -> Any:
    x509 = _crypto()
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"ubswarm fleet {fleet}"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san_entry(name: str) -> Any:
    x509 = _crypto()
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _make_ca(swarm: str, fleet: str) -> tuple[Any, Any]:
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes

    key = _new_key()
    name = _name(f"ubswarm CA {swarm}", fleet)
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _make_leaf(cn: str, sans: Sequence[str], fleet: str, ca_cert: Any, ca_key: Any) -> tuple[Any, Any]:
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = _new_key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(_name(cn, fleet)).issuer_name(ca_cert.subject)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=LEAF_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False, key_agreement=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName([_san_entry(n) for n in sans]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return cert, key


def _load_cert(path: Path) -> Any:
    try:
        return _crypto().load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise ConfigError(f"not a PEM certificate ({exc}); delete it and rerun ubswarm certs", file=str(path)) from exc


def _sans_of(cert: Any) -> set[str]:
    x509 = _crypto()
    try:
        ext = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return {str(v) for v in ext.get_values_for_type(x509.DNSName)} | {
        str(v) for v in ext.get_values_for_type(x509.IPAddress)}


def _still_good(path: Path, key_path: Path, cn: str, sans: Iterable[str], ca_cert: Any) -> bool:
    """True if the certificate at ``path`` is this CA's, for ``cn``, with every name of ``sans``, unexpired."""
    from cryptography.x509.oid import NameOID

    if not (path.is_file() and key_path.is_file()):
        return False
    cert = _load_cert(path)
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    from cryptography.exceptions import InvalidSignature

    try:
        cert.verify_directly_issued_by(ca_cert)
    except (InvalidSignature, ValueError, TypeError):
        return False
    fresh = cert.not_valid_after_utc > dt.datetime.now(dt.UTC) + dt.timedelta(days=1)
    from cryptography.hazmat.primitives import serialization as ser

    try:
        key = ser.load_pem_private_key(key_path.read_bytes(), password=None)
    except (ValueError, TypeError):
        return False
    pub = ser.PublicFormat.SubjectPublicKeyInfo
    same_key = key.public_key().public_bytes(ser.Encoding.DER, pub) == cert.public_key().public_bytes(ser.Encoding.DER, pub)
    return cns == [cn] and fresh and same_key and {str(ipaddress.ip_address(s)) if _is_ip(s) else s for s in sans} <= _sans_of(cert)


def _is_ip(s: str) -> bool:
    try:
        ipaddress.ip_address(s)
    except ValueError:
        return False
    return True


def make_pki(out: str | os.PathLike[str], swarm: str, fleet_name: str, ids: Sequence[Identity], *,
             sans: Mapping[str | None, Sequence[str]] | None = None) -> CertReport:
    """Make (or complete) the PKI of ``ids`` in ``out``; see the module docstring.

    ``sans`` maps an identity id (or None: every identity) to extra names for its certificate.
    """
    from cryptography.hazmat.primitives import serialization as ser

    check_name(swarm, "swarm name")
    extra = {k: tuple(v) for k, v in (sans or {}).items()}
    unknown = sorted(k for k in extra if k is not None and k not in {i.id for i in ids})
    if unknown:
        raise ConfigError(f"--san names unknown identit{'y' if len(unknown) == 1 else 'ies'} {', '.join(unknown)}; "
                          f"known: {', '.join(i.id for i in ids)}")
    d = Path(out)
    if not d.exists():
        d.mkdir(parents=True)
        os.chmod(d, 0o700)  # a directory we make holds keys: its owner's only (an existing one is left as it is)
    report = CertReport(d)
    old = _read_manifest(d)
    if old is not None and old.get("swarm") != swarm:
        raise ConfigError(f"this PKI was made for swarm {old.get('swarm')!r}, not {swarm!r}; "
                          f"pass --swarm {old.get('swarm')} or give another --out", file=str(d))
    ca_path, ca_key_path = d / CA_FILE, d / CA_KEY
    if ca_path.is_file() and ca_key_path.is_file():
        ca_cert = _load_cert(ca_path)
        try:
            ca_key = ser.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"cannot read the CA key ({exc}); restore it or start a new PKI in another directory",
                              file=str(ca_key_path)) from exc
    elif ca_path.exists() or ca_key_path.exists():
        raise ConfigError(f"{CA_FILE} and {CA_KEY} must both be present (one is missing); restore it, "
                          "or remove the directory to start a new PKI (every certificate is then remade)", file=str(d))
    else:
        ca_cert, ca_key = _make_ca(swarm, fleet_name)
        _write_private(ca_key_path, _key_pem(ca_key))
        _write_public(ca_path, _cert_pem(ca_cert))
        report.ca_created = True
    for ident in ids:
        cn = common_name(ident.id, swarm)
        names = list(dict.fromkeys((cn, ident.id, *BASE_SANS, *extra.get(None, ()), *extra.get(ident.id, ()))))
        cert_path, key_path = d / f"{ident.id}.pem", d / f"{ident.id}.key"
        existed = cert_path.exists()
        if _still_good(cert_path, key_path, cn, names, ca_cert):
            report.kept.append(ident.id)
            continue
        if existed:
            names = list(dict.fromkeys([*names, *sorted(_sans_of(_load_cert(cert_path)))]))  # keep what it had
        cert, key = _make_leaf(cn, names, fleet_name, ca_cert, ca_key)
        _write_private(key_path, _key_pem(key))
        _write_public(cert_path, _cert_pem(cert))
        (report.reissued if existed else report.created).append(ident.id)
    policy = acl_policy(swarm, ids)
    _write_public(d / ACL_FILE, to_json5(policy, header=(
        f"Zenoh access control for swarm {swarm!r}, fleet {fleet_name!r}: made by ubswarm certs.\n"
        "Every process started with --secure enforces this policy, derived again from pki.json (so editing this\n"
        "copy changes nothing): edit the fleet file and rerun ubswarm certs, then restart the nodes.")).encode())
    manifest = {"swarm": swarm, "fleet": fleet_name,
                "identities": [{"id": i.id, "role": i.role, "robots": list(i.robots)} for i in ids]}
    _write_public(d / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode())
    return report


def _read_manifest(d: Path) -> dict[str, Any] | None:
    path = d / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"not valid json ({exc}); rerun ubswarm certs --fleet F --out {d}", file=str(path)) from exc
    if not isinstance(data, dict):
        raise ConfigError(f"expected a json object; rerun ubswarm certs --fleet F --out {d}", file=str(path))
    return data


def load_pki(path: str | os.PathLike[str]) -> Pki:
    """Read a PKI directory ``ubswarm certs`` made; ConfigError naming what is missing and how to make it."""
    d = Path(path)
    hint = f"make it with: ubswarm certs --fleet FLEET.toml --out {d}"
    if not d.is_dir():
        raise ConfigError(f"no such PKI directory; {hint}", file=str(d))
    data = _read_manifest(d)
    if data is None or not (d / CA_FILE).is_file():
        raise ConfigError(f"not a PKI directory (no {MANIFEST} or {CA_FILE}); {hint}", file=str(d))
    try:
        ids = tuple(Identity(str(i["id"]), str(i["role"]), tuple(str(r) for r in i.get("robots", ())))
                    for i in data["identities"])
        pki = Pki(d, check_name(data["swarm"], "swarm name"), str(data.get("fleet", "")), ids)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{MANIFEST} is malformed ({exc}); {hint}", file=str(d)) from exc
    return pki


def secure_settings(pki_dir: str | os.PathLike[str], role: str, *, identity: str | None = None,
                    robots: Sequence[str] = (), swarm: str | None = None) -> TlsSettings:
    """What ``--secure DIR`` means for a process of ``role``: its identity's TLS settings and the policy.

    ``swarm``: the swarm the caller was told to join; it must be the PKI's.  The identity is
    ``identity`` if given, else the role's own (:func:`.identity.pick_identity`).
    """
    from .identity import pick_identity

    pki = load_pki(pki_dir)
    if swarm is not None and swarm != pki.swarm:
        raise ConfigError(f"the certificates are for swarm {pki.swarm!r}, not {swarm!r}; pass --swarm {pki.swarm} "
                          f"or make a PKI for {swarm} (ubswarm certs --swarm {swarm})", file=str(pki.dir))
    ident = pick_identity(pki.identities, role, explicit=identity, robots=robots, where=str(pki.dir))
    return pki.tls(ident.id)


def write_bundle(pki_dir: str | os.PathLike[str], ident: str, out: str | os.PathLike[str]) -> list[str]:
    """Write ``out``, a tar of exactly what node ``ident`` needs: the CA certificate, pki.json, its own
    certificate and key (each 0600; never the CA's key).  Returns the member names.  Unpack it into
    the directory ``--secure`` names on that machine."""
    import io
    import tarfile

    pki = load_pki(pki_dir)
    pki.identity(ident)  # ConfigError naming the known ones
    files = [pki.ca, pki.dir / MANIFEST, pki.cert(ident), pki.key(ident)]
    for f in files:
        if not f.is_file():
            raise ConfigError(f"{f.name} is missing; rerun ubswarm certs --fleet F --out {pki.dir}", file=str(pki.dir))
    target = Path(out)
    tmp = target.with_name(target.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # it holds a private key
    with os.fdopen(fd, "wb") as fh, tarfile.open(fileobj=fh, mode="w") as tar:
        for f in files:
            data = f.read_bytes()
            info = tarfile.TarInfo(f.name)
            info.size, info.mode, info.mtime = len(data), 0o600, int(f.stat().st_mtime)
            tar.addfile(info, io.BytesIO(data))
    os.replace(tmp, target)
    return [f.name for f in files]

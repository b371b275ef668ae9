"""Signed mission specs: only the supervisor or an operator announces a mission, and anyone may relay it.

With ``--secure`` the ACL lets only the supervisor and the operators *put* a
spec, but every robot answers catch-up queries with the specs it knows (late
joiners and re-reads need them), so a robot's reply could carry a mission
nobody announced.  The issuer therefore signs the spec (:class:`SpecSigner`,
with its own key from ``ubswarm certs``: EC P-256, ECDSA with SHA-256; an
Ed25519 key works as well) and puts its certificate beside the signature
(:class:`~ubswarm_mesh.wire.messages.Seal`).  Every robot checks the seal
(:class:`SpecIssuers`): the certificate is signed by the fleet CA, its common
name is ``<id>.<swarm>`` of a supervisor or operator identity of the PKI, and
its key signed exactly this spec.  Nothing else is trusted: not the envelope's
origin, not who relayed it.

What is signed: a fixed prefix naming the swarm, then the spec without its
seal as the codec writes it (one deterministic MessagePack encoding; a relay
decodes and re-encodes to the same bytes).  Pure but for the CPU: no clock, no
files once built (certificate expiry is the TLS link's check, not this one's).
"""

from __future__ import annotations

import base64
import binascii
import functools
import os
import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ..errors import ConfigError, WireError
from ..wire import codec
from ..wire.messages import Envelope, MissionSpec, Seal
from .identity import common_name

__all__ = ["ISSUER_ROLES", "SpecSigner", "SpecIssuers", "signed_bytes", "signer_for", "issuers_for", "issuer_ids"]

ISSUER_ROLES = ("supervisor", "operator")  # the identities whose specs are believed
_PREFIX = b"ubswarm mission spec v1\n"
_CACHE = 256  # seals checked and remembered


def signed_bytes(spec: MissionSpec, swarm: str) -> bytes:
    """What a seal signs: the prefix, the swarm, and ``spec`` without its seal, as the codec encodes it."""
    body = codec.encode(Envelope(body=replace(spec, seal=None), origin="seal", seq=0, ts=0.0))
    return _PREFIX + swarm.encode() + b"\n" + body


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: str, what: str) -> bytes:
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError) as exc:
        raise ValueError(f"the seal's {what} is not base64") from exc


class SpecSigner:
    """Signs specs as one identity: its private key and certificate (the files of ``ubswarm certs``)."""

    def __init__(self, key: Any, cert_der: bytes, swarm: str, identity: str = "") -> None:
        self._key = key
        self._cert = _b64(cert_der)
        self.swarm = swarm
        self.identity = identity

    @classmethod
    def from_files(cls, cert: str | os.PathLike[str], key: str | os.PathLike[str], swarm: str,
                   identity: str = "") -> SpecSigner:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization as ser

        try:
            c = x509.load_pem_x509_certificate(Path(cert).read_bytes())
            k = ser.load_pem_private_key(Path(key).read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"cannot read the signing certificate or key ({exc}); rerun ubswarm certs",
                              file=str(key)) from exc
        return cls(k, c.public_bytes(ser.Encoding.DER), swarm, identity)

    def sign(self, spec: MissionSpec) -> MissionSpec:
        """``spec`` with this identity's seal (any seal it had is replaced)."""
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec, ed25519

        data = signed_bytes(spec, self.swarm)
        if isinstance(self._key, ed25519.Ed25519PrivateKey):
            sig = self._key.sign(data)
        elif isinstance(self._key, ec.EllipticCurvePrivateKey):
            try:  # deterministic (RFC 6979) where the package has it: one spec, one seal
                sig = self._key.sign(data, ec.ECDSA(hashes.SHA256(), deterministic_signing=True))
            except TypeError:
                sig = self._key.sign(data, ec.ECDSA(hashes.SHA256()))
        else:
            raise ConfigError(f"cannot sign with a {type(self._key).__name__}: an EC or Ed25519 key is needed "
                              "(the keys ubswarm certs makes are EC P-256)")
        return replace(spec, seal=Seal(self._cert, _b64(sig)))


@dataclass(frozen=True, slots=True)
class SpecIssuers:
    """Whose specs a robot believes: the fleet CA's certificate (DER) and the ids allowed to issue.

    Hashable and immutable: it goes into the coordinator's ``Params``."""

    swarm: str
    ca_der: bytes
    ids: frozenset[str]

    def check(self, spec: MissionSpec) -> str | None:
        """None if ``spec`` carries a seal of one of :attr:`ids`; else why not (one line).

        The certificate is checked first (remembered per certificate: a fleet has few), so a spec
        sealed by a robot or a stranger is refused before the spec is even encoded."""
        if spec.seal is None:
            return "it is not signed (with --secure only a spec the supervisor or an operator signed counts)"
        issuer = _issuer(self, spec.seal.cert)
        if isinstance(issuer, str):
            return issuer
        signer, key = issuer
        try:
            data = signed_bytes(spec, self.swarm)
        except WireError as exc:
            return f"it cannot be encoded to check its seal ({exc})"
        import hashlib  # lazy: only a sealed spec needs it (OpenSSL's libcrypto is ~3 MiB resident)

        memo = (self, spec.seal.cert, spec.seal.sig, hashlib.sha256(data).digest())
        with _lock:
            if memo in _checked:
                _checked.move_to_end(memo)
                return _checked[memo]
        why = _verify(key, signer, spec.seal.sig, data)
        with _lock:
            _checked[memo] = why
            while len(_checked) > _CACHE:
                _checked.popitem(last=False)
        return why


# signatures checked, by (issuers, seal, digest of what it signs): a re-read re-sends the same few specs
_checked: OrderedDict[tuple[SpecIssuers, str, str, bytes], str | None] = OrderedDict()
_lock = threading.Lock()


@functools.lru_cache(maxsize=64)
def _issuer(trust: SpecIssuers, cert_b64: str) -> str | tuple[str, Any]:
    """(issuer id, public key) of a seal's certificate, or why it is no issuer's."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.x509.oid import NameOID

    try:
        cert = x509.load_der_x509_certificate(_unb64(cert_b64, "certificate"))
    except ValueError as exc:
        return f"its seal is malformed ({exc})"
    try:
        cert.verify_directly_issued_by(_ca(trust.ca_der))
    except (InvalidSignature, ValueError, TypeError):
        return "its seal's certificate is not signed by this fleet's CA"
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    signer = next((i for i in sorted(trust.ids) if cns == [common_name(i, trust.swarm)]), None)
    if signer is None:
        return (f"it is signed by {', '.join(map(str, cns)) or 'a nameless certificate'}, not by the supervisor "
                "or an operator")
    return signer, cert.public_key()


def _verify(key: Any, signer: str, sig_b64: str, data: bytes) -> str | None:
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec, ed25519

    try:
        sig = _unb64(sig_b64, "signature")
    except ValueError as exc:
        return f"its seal is malformed ({exc})"
    try:
        if isinstance(key, ed25519.Ed25519PublicKey):
            key.verify(sig, data)
        elif isinstance(key, ec.EllipticCurvePublicKey):
            key.verify(sig, data, ec.ECDSA(hashes.SHA256()))
        else:
            return f"its seal's key is a {type(key).__name__}, neither EC nor Ed25519"
    except InvalidSignature:
        return f"its seal does not match its content (signed by {signer}, then changed)"
    return None


@functools.lru_cache(maxsize=8)
def _ca(der: bytes) -> Any:
    from cryptography import x509

    return x509.load_der_x509_certificate(der)


def _pki_of(tls: Any) -> Any:
    from .pki import load_pki

    return load_pki(Path(tls.ca).parent)


def issuers_for(tls: Any) -> SpecIssuers | None:
    """The issuers a process on these TLS settings (``--secure DIR``) believes; None without TLS."""
    if tls is None:
        return None
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization as ser

    pki = _pki_of(tls)
    ca = x509.load_pem_x509_certificate(Path(tls.ca).read_bytes())
    return SpecIssuers(pki.swarm, ca.public_bytes(ser.Encoding.DER), issuer_ids(pki.identities))


def issuer_ids(identities: Iterable[Any]) -> frozenset[str]:
    return frozenset(i.id for i in identities if i.role in ISSUER_ROLES)


def signer_for(tls: Any) -> SpecSigner | None:
    """A signer for a process on these TLS settings when its identity may issue specs; else None."""
    if tls is None:
        return None
    if tls.role and tls.role not in ISSUER_ROLES:
        return None  # a robot, gateway or router: it relays seals, it makes none
    pki = _pki_of(tls)
    ident = tls.identity
    role = tls.role or next((i.role for i in pki.identities if i.id == ident), "")
    if role not in ISSUER_ROLES:
        return None
    return SpecSigner.from_files(tls.cert, tls.key, pki.swarm, ident)

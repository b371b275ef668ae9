"""Options every mesh command shares, and turning them into a session.

Precedence and the embedded default are :mod:`ubswarm_mesh.mesh.connect`'s,
the one path :class:`ubswarm_mesh.Swarm` takes too: a command-line argument,
then the environment (``UBSWARM_SWARM``, ``UBSWARM_CONNECT``,
``UBSWARM_LISTEN``, ``UBSWARM_ZENOH_CONFIG``), then the Zenoh json5 file, then
peers on loopback dialling the rendezvous ports ``tcp/127.0.0.1:7447..7462``.

Plain text stays on this machine: without ``--secure``, a command whose
listen or connect endpoints leave loopback, or whose config enables
multicast scouting, refuses to start (exit 2) unless given ``--insecure``.

``--secure DIR`` (env ``UBSWARM_SECURE``; a PKI ``ubswarm certs`` made) turns
every link into mutual TLS with the certificate of this process's identity
and loads the fleet's access-control policy; endpoints become ``tls/``.  The
identity is ``--identity ID``, else the command's own: the robot (one robot),
the smallest gateway listing the robots (several), ``supervisor``, the first
router, or the first operator (every tool).  Without ``--swarm`` the PKI's
swarm is used.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from ..clock import ScaledClock
from ..mesh.connect import (
    BASE_PORT,
    RENDEZVOUS,
    TOOL_LISTEN,
    file_lease_s,
    plain_exposure,
    resolve_connection,
    swarm_name,
)
from .main import UsageError

__all__ = ["add_mesh_args", "add_secure_args", "add_speed_arg", "mesh_config", "file_lease_s", "swarm_of", "clock_of",
           "BASE_PORT", "RENDEZVOUS", "TOOL_LISTEN", "env_list", "client_of", "open_peer_session", "tls_of",
           "ENV_SECURE", "require_commander", "check_plain"]

ENV_SECURE = "UBSWARM_SECURE"


def add_mesh_args(p: argparse.ArgumentParser, *, lease: bool = True) -> None:
    """The connection options; ``lease=False`` leaves out ``--lease`` (a command using it for its own lease)."""
    g = p.add_argument_group("mesh connection")
    g.add_argument("--swarm", default=None, help="swarm name, the key prefix ubswarm/<swarm>/ (env UBSWARM_SWARM; default 'default')")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable; env UBSWARM_CONNECT, comma-separated)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; env UBSWARM_LISTEN)")
    g.add_argument("--config", default=None, metavar="FILE", help="a Zenoh json5 config file (env UBSWARM_ZENOH_CONFIG); arguments override it")
    if lease:
        g.add_argument("--lease", type=float, default=None, metavar="S",
                       help="seconds after which a silent peer is declared gone (Zenoh lease; default: the --config file's, "
                            "else 1 when every endpoint is on loopback, else 10); give every node of a swarm the same")
    add_secure_args(g)


def add_secure_args(g: Any) -> None:
    g.add_argument("--secure", default=None, metavar="DIR",
                   help="mutual TLS and the fleet's access control, with the certificates `ubswarm certs` wrote to DIR "
                        "(env UBSWARM_SECURE); endpoints become tls/")
    g.add_argument("--identity", default=None, metavar="ID",
                   help="with --secure: the certificate to use (default: this command's own, e.g. the robot, "
                        "'supervisor' or the first operator)")
    g.add_argument("--insecure", action="store_true",
                   help="accept clear text beyond this machine on purpose: endpoints off loopback or multicast "
                        "scouting without --secure (anyone on the network can read and command the swarm)")


def add_speed_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="run mission time X times faster than wall time (every process of a run must agree)")


def _secure_dir(args: argparse.Namespace) -> str | None:
    return getattr(args, "secure", None) or os.environ.get(ENV_SECURE) or None


def swarm_of(args: argparse.Namespace) -> str:
    named = args.swarm or os.environ.get("UBSWARM_SWARM")
    pki_dir = _secure_dir(args)
    if pki_dir is not None:
        from ..security.pki import load_pki

        pki = load_pki(pki_dir)
        if named and named != pki.swarm:
            raise ValueError(f"--swarm {named} but the certificates in {pki_dir} are for swarm {pki.swarm!r}; "
                             f"pass --swarm {pki.swarm} or make a PKI for {named} (ubswarm certs --swarm {named})")
        return pki.swarm
    return swarm_name(args.swarm)


def tls_of(args: argparse.Namespace, role: str, robots: Sequence[str] = ()) -> Any:
    """The TlsSettings of ``--secure`` for a process of ``role`` (None without ``--secure``)."""
    pki_dir = _secure_dir(args)
    if pki_dir is None:
        if getattr(args, "identity", None):
            raise ValueError("--identity only means something with --secure DIR")
        return None
    from ..security.pki import secure_settings

    return secure_settings(pki_dir, role, identity=getattr(args, "identity", None), robots=robots,
                           swarm=swarm_of(args))


COMMANDERS = ("operator", "supervisor")  # the roles the ACL lets put commands and mission specs


def require_commander(cfg: Any, what: str) -> None:
    """Refuse up front what the ACL would silently drop: ``what`` from an identity that may not command."""
    tls = cfg.tls
    if tls is not None and tls.role not in COMMANDERS:
        raise ValueError(f"{what} needs an operator or the supervisor, but --identity {tls.identity} is a {tls.role}: "
                         "the access control would drop it; use an operator's identity (the default)")


def clock_of(args: argparse.Namespace) -> ScaledClock:
    speed = getattr(args, "speed", 1.0)
    if not (speed and speed > 0):
        raise ValueError(f"--speed must be > 0, got {speed}")
    # epoch 0: every process at the same speed reads the same mission clock
    return ScaledClock(speed, epoch=0.0)


def env_list(name: str) -> list[str] | None:
    v = os.environ.get(name)
    return [e.strip() for e in v.split(",") if e.strip()] if v else None


def mesh_config(args: argparse.Namespace, *, listen_default: Sequence[str] = TOOL_LISTEN, role: str = "operator",
                robots: Sequence[str] = ()):  # type: ignore[no-untyped-def]
    """The MeshConfig for these arguments (see :func:`ubswarm_mesh.mesh.connect.resolve_connection`).

    Without ``--listen`` (or a json5 file) a tool listens on a random loopback
    port only: never on every interface.  ``role`` and ``robots`` pick the
    ``--secure`` identity.
    """
    cfg = resolve_connection(connect=args.connect, listen=args.listen, config_file=args.config,
                             lease_s=getattr(args, "lease", None), listen_default=listen_default)
    tls = tls_of(args, role, robots)
    cfg = cfg if tls is None else replace(cfg, tls=tls)
    check_plain(cfg, args)
    return cfg


def check_plain(cfg: Any, args: argparse.Namespace) -> None:
    """Refuse (UsageError, exit 2) a plain-text config that leaves this machine, unless ``--insecure``."""
    insecure = bool(getattr(args, "insecure", False))
    if cfg.tls is not None:
        if insecure:
            raise UsageError("--secure and --insecure contradict each other; give one of them")
        return
    if insecure:
        return
    where = plain_exposure(cfg)
    if where is not None:
        raise UsageError(f"{where} would carry the swarm in clear text beyond this machine; "
                         "use --secure DIR (certificates from `ubswarm certs`), or --insecure to accept clear text")


def check_keyexpr(sel: str) -> str:
    """``sel`` if Zenoh takes it as a key expression, else one UsageError naming it (exit 2)."""
    import zenoh

    try:
        zenoh.KeyExpr(sel)
    except zenoh.ZError as exc:
        raise UsageError(f"invalid key expression {sel!r}: {exc}") from None
    return sel


def client_of(args: argparse.Namespace, **kw):  # type: ignore[no-untyped-def]
    """The :class:`ubswarm_mesh.Swarm` for these arguments, connected as :func:`mesh_config` says."""
    from ..client import Swarm

    return Swarm(swarm_of(args), mesh=mesh_config(args), **kw)


def open_peer_session(cfg):  # type: ignore[no-untyped-def]
    """A session that others dial, as ``ubswarm peer`` opens it: on ``cfg``'s listeners (or its json5 file),
    else on the first free port of the rendezvous range.  Returns ``(session, where it listens)``."""
    from ..mesh.gateway import open_on_free_port
    from ..mesh.session import open_session
    from ..security.tls import secure_endpoint

    if cfg.listen or cfg.config_file:
        shown = [secure_endpoint(e) if cfg.tls else e for e in cfg.listen]
        return open_session(cfg), ",".join(shown) or cfg.config_file
    session, port = open_on_free_port(cfg, "127.0.0.1", BASE_PORT, RENDEZVOUS)
    return session, f"{'tls' if cfg.tls else 'tcp'}/127.0.0.1:{port}"

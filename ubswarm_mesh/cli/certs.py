"""Make the fleet's certificates and access-control policy, for ``--secure DIR`` on every mesh command.

  ubswarm certs --fleet deploy/fleets/paper.toml --out pki/ [--swarm S] [--san R1=10.0.0.11]
  ubswarm certs --fleet deploy/fleets/paper.toml --print-acl
  ubswarm certs --out pki/ --bundle R1 R1.tar

Writes to DIR a fleet CA (ca.pem, ca.key) and, for every identity the fleet
file names (each robot, each [[gateway]] or the implied gateway of every
robot, the supervisor, each operator and router), <id>.pem and <id>.key:
common name <id>.<swarm>, for server and client use, subject alternative
names <id>.<swarm>, <id>, localhost, 127.0.0.1, ::1 and each --san.  Keys
are 0600.  Running it again keeps the CA and every certificate still valid
and adds what is missing (a robot added to the fleet, a new --san).  It also
writes acl.json5, the policy every --secure process enforces (derived from
pki.json; docs/design.md "Access control").  Copy ca.pem, pki.json and a
node's own <id>.pem/<id>.key to each machine; ca.key stays with whoever signs.
``--bundle ID OUT.tar`` packs exactly those four files for node ID (0600):
copy the tar to the machine and unpack it into the directory its --secure names.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from ..kb import load_fleet
from .common import swarm_of
from .main import UsageError

__all__ = ["add_parser", "run"]


def add_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fleet", metavar="FILE", default=None, help="the fleet file whose identities get certificates")
    p.add_argument("--out", metavar="DIR", default=None, help="the PKI directory to make or complete")
    p.add_argument("--swarm", default=None,
                   help="the swarm these certificates are for (env UBSWARM_SWARM; default 'default'; kept in DIR)")
    p.add_argument("--san", action="append", default=[], metavar="[ID=]HOST",
                   help="one more subject alternative name (DNS name or IP) for ID's certificate, or for every "
                        "certificate without ID= (repeatable): the addresses other nodes dial it at")
    p.add_argument("--print-acl", action="store_true",
                   help="print the access-control policy (json5) on stdout; with --fleet and no --out nothing is written")
    p.add_argument("--bundle", nargs=2, default=None, metavar=("ID", "OUT.tar"),
                   help="write OUT.tar with what node ID needs from --out DIR (ca.pem, pki.json, ID.pem, ID.key; "
                        "0600), to copy to that machine")
    p.add_argument("--json", action="store_true", help="report what was made as JSON")


def _sans(items: list[str]) -> dict[str | None, list[str]]:
    out: dict[str | None, list[str]] = defaultdict(list)
    for item in items:
        ident, sep, host = item.rpartition("=")
        if not host or (sep and not ident):
            raise UsageError(f"--san {item!r}: give HOST or ID=HOST, e.g. --san R1=10.0.0.11")
        out[ident or None].append(host)
    return dict(out)


def _existing_swarm(out: str | None) -> str | None:
    """The swarm of the PKI already in ``out`` (re-running needs no --swarm), if any."""
    from ..security.pki import MANIFEST

    if out is None or not (Path(out) / MANIFEST).is_file():
        return None
    from ..security.pki import load_pki

    return load_pki(out).swarm


def run(args: argparse.Namespace) -> int:
    from ..security.acl import acl_policy, to_json5
    from ..security.identity import identities
    from ..security.pki import load_pki, make_pki

    if args.bundle is not None and args.out is None:
        raise UsageError("--bundle ID OUT.tar needs --out DIR: the PKI directory ubswarm certs made (or makes, with --fleet)")
    if args.bundle is not None and args.fleet is None:
        return _bundle(args)
    if args.fleet is None and not (args.print_acl and args.out):
        raise UsageError("give --fleet FILE (and --out DIR to write certificates), or --print-acl --out DIR")
    if args.fleet is None:
        print(load_pki(args.out).acl_file.read_text(), end="")
        return 0
    fleet = load_fleet(args.fleet)
    swarm = args.swarm or _existing_swarm(args.out) or swarm_of(argparse.Namespace(swarm=None, secure=None))
    ids = identities(fleet)
    if args.out is None:
        if not args.print_acl:
            raise UsageError("give --out DIR for the certificates (or --print-acl to only print the policy)")
        print(to_json5(acl_policy(swarm, ids), header=f"Zenoh access control for swarm {swarm!r}, fleet {fleet.name!r}"),
              end="")
        return 0
    rep = make_pki(args.out, swarm, fleet.name, ids, sans=_sans(args.san))
    if args.bundle is not None:
        return _bundle(args)
    if args.print_acl:
        print(load_pki(args.out).acl_file.read_text(), end="")
        return 0
    if args.json:
        print(json.dumps({"dir": str(rep.dir), "swarm": swarm, "fleet": fleet.name, "ca_created": rep.ca_created,
                          "created": rep.created, "reissued": rep.reissued, "kept": rep.kept}, indent=1))
        return 0
    print(f"PKI for swarm '{swarm}', fleet '{fleet.name}' in {rep.dir}: CA {'created' if rep.ca_created else 'kept'}")
    for what, names in (("created", rep.created), ("reissued", rep.reissued), ("kept", rep.kept)):
        if names:
            print(f"  {what}: {', '.join(names)}")
    print(f"  access control: {rep.dir / 'acl.json5'}")
    print(f"next: ubswarm peer --fleet {args.fleet} --secure {rep.dir}   (and --secure {rep.dir} on every other command)",
          file=sys.stderr)
    return 0


def _bundle(args: argparse.Namespace) -> int:
    from ..security.pki import write_bundle

    ident, tar = args.bundle
    names = write_bundle(args.out, ident, tar)
    if args.json:
        print(json.dumps({"bundle": tar, "identity": ident, "files": names}))
    else:
        print(f"{tar}: {', '.join(names)} for {ident}; on that machine: mkdir -p DIR && tar -xf {Path(tar).name} "
              "-C DIR, then --secure DIR")
    return 0

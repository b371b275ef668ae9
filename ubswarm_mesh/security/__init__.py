"""Securing a fleet: its identities, their certificates (``ubswarm certs``), the ACL they are held to.

:mod:`.identity` says who a fleet file names (robots, gateways, the supervisor,
operators, routers) and which robots' keys each may write; :mod:`.acl` derives
the Zenoh ``access_control`` policy from that (pure); :mod:`.pki` makes and
reads the certificates on disk; :mod:`.tls` turns a PKI directory and an
identity into the Zenoh settings of ``--secure DIR``.
"""

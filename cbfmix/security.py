"""Authenticated Zenoh sessions and per-role access control (mutual TLS, default deny).

Every process of a secured run holds one *identity*: an X.509 certificate whose common name is
its role (``agent-3``, ``sim``, ``mocap``, ``operator``, ``launcher``, ``router``), signed by
the run's (or the lab's) certificate authority, with its private key. Every link is a ``tls/``
endpoint with mutual TLS (``transport/link/protocols`` allows nothing else): each end proves it
holds a key the CA certified, so a session without such an identity cannot open a link at all,
and a process that connects checks it reached the run's router or peer, not an impostor.

Every process (the router and each peer alike) then filters the messages on its own links by
the certified common name of the other end (Zenoh's ``access_control``, default deny; the same
policy, ``acl.json``, beside every identity): agent i may publish only ``robot/i/cmd`` and
``agent/i/**`` and declare only its own liveliness token, the simulator only ``sim/truth``, and
so on (:func:`grants`). A message is checked where it is received (``ingress``) and where it is
sent (``egress``: a process sends a subscriber only what that subscriber is granted), so a
direct peer link (the swarm's default neighbours mode) is checked by the receiving process like
a link to the router; a compromised process that enforces nothing can still only send what its
receivers accept from its identity. Messages the router forwards arrive with the router's
identity, which is granted everything: the router checked them against their sender's grant.

Why mutual TLS and not user/password: a password is a shared secret the verifying side must
hold (the router's dictionary holds every process's password, and peers checking each other
would need each other's), and a client cannot check that its router is genuine; with
certificates each machine holds only its own private key and the CA certificate (public). The
cost per message is measured in ``benchmarks/bench_transport_floor.py`` (secured and unsecured
side by side).

Layouts:

- per run (``cbfmix swarm``): :func:`create_identities` writes a fresh CA and one identity per
  process into a private temporary directory (mode 0700, files 0600); the CA's private key is
  never written; the directory is removed when the run ends (:class:`RunSecrets`).
- a lab (``cbfmix identities DIR``): ``DIR/<role>/`` holds ``ca.pem``, ``cert.pem``,
  ``key.pem`` and ``acl.json`` (the policy for the lab's robots, not secret); each
  machine gets only its own ``DIR/<role>`` directory. ``--security PATH`` takes either that
  directory or the lab directory itself (the process then uses ``PATH/<its role>``).
"""

from __future__ import annotations

import atexit
import datetime
import ipaddress
import json
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from cbfmix.errors import UsageError
from cbfmix.protocol import Keys

CA_FILE, CERT_FILE, KEY_FILE, ACL_FILE = "ca.pem", "cert.pem", "key.pem", "acl.json"
FIXED_ROLES = ("router", "launcher", "sim", "mocap", "operator")
VALID_DAYS = 365  # a lab's identities; a run's live as long as the run (they are deleted)
ROLE_RE = re.compile(
    r"^(router|launcher|sim|mocap|operator|driver|monitor|agent-[1-9][0-9]*|bridge-[1-9][0-9]*"
    r"|agents-[1-9][0-9]*-[1-9][0-9]*)$"
)
LAB_ROLES = ("driver", "monitor")  # a lab's processes that cbfmix swarm does not start
# cbfmix driver's default cmd_vel key (cbfmix.driver.DEFAULT_TEMPLATE): the keys the driver may
# publish and robot i's ROS 2 bridge (role bridge-i) may receive, outside the namespace
CMD_VEL_TEMPLATE = "nexus{id}/cmd_vel"
MODULE_ROLES = {
    "cbfmix.sim.main": "sim",
    "cbfmix.mocap_bridge.main": "mocap",
    "cbfmix.operator.main": "operator",
    "cbfmix.router": "router",
    "cbfmix.driver": "driver",  # the lab's ROS 2 command output (grants: see docs/lab.md)
    "cbfmix.monitor": "monitor",  # a lab run's observer (subscribes only)
    "cbfmix.swarm": "launcher",
}


class SecurityError(UsageError):
    """Missing or unreadable identity files, a bad role, a non-TLS endpoint."""


def agent_role(rid: int) -> str:
    return f"agent-{int(rid)}"


def host_role(first: int, last: int) -> str:
    """One process hosting the agents of robots ``first``..``last`` (``cbfmix agent --id A-B``)."""
    return f"agents-{int(first)}-{int(last)}"


def hosted_robots(role: str) -> tuple[int, ...]:
    """The robots an ``agent-i`` or ``agents-a-b`` role acts for (empty for other roles)."""
    if role.startswith("agent-"):
        return (int(role.split("-", 1)[1]),)
    if role.startswith("agents-"):
        a, b = role.split("-")[1:]
        return tuple(range(int(a), int(b) + 1))
    return ()


def roles_for(
    n_robots: int, *, operator: bool = True, hosts: list[tuple[int, int]] | None = None
) -> list[str]:
    """Every identity a run (or lab) with ``n_robots`` robots needs; ``hosts`` are the
    ``(first, last)`` robot blocks that share a process (one ``agents-a-b`` identity each)."""
    if n_robots < 1:
        raise SecurityError(f"a team needs at least one robot, got {n_robots}")
    fixed = [r for r in FIXED_ROLES if operator or r != "operator"]
    if hosts is None:
        hosts = [(i, i) for i in range(1, n_robots + 1)]
    return fixed + [agent_role(a) if a == b else host_role(a, b) for a, b in hosts]


# ------------------------------------------------------------------ certificates


def _write_private(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 from the start (never world-readable, even briefly)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, 0o600)  # O_CREAT's mode does not change an existing file's


def create_identities(
    directory: str | Path,
    roles: list[str],
    *,
    ca_name: str = "cbfmix run CA",
    days: int = VALID_DAYS,
    acl: dict | None = None,
    hosts: tuple[str, ...] = (),
) -> Path:
    """A fresh CA and one identity per role under ``directory/<role>/``; returns ``directory``.

    Keys are ECDSA P-256; every certificate names ``localhost``, ``127.0.0.1`` and ``hosts``
    (host names or IP addresses: a client checks the router's name against them) and is
    valid for both ends of a link. The CA's private key exists only in memory here: adding an
    identity later means creating a new set (see docs/security.md, rotation). ``acl`` (the
    run's policy) is written beside every identity (``<role>/acl.json``).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    bad = [
        r
        for r in roles
        if not ROLE_RE.match(r) or (r.startswith("agents-") and len(hosted_robots(r)) < 2)
    ]
    if bad:
        raise SecurityError(f"not a role name: {bad[0]!r} (router, launcher, sim, mocap, operator,"
                            " agent-N, agents-A-B with A < B)")  # fmt: skip
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True, mode=0o700)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_subject)
        .issuer_name(ca_subject)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )  # fmt: skip
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
    names: list = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    san = x509.SubjectAlternativeName(names)
    usage = x509.ExtendedKeyUsage(
        [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    aki = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key())
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca_subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(san, critical=False)
            .add_extension(usage, critical=False)
            .add_extension(aki, False)
            .sign(ca_key, hashes.SHA256())
        )  # fmt: skip
        d = root / role
        d.mkdir(exist_ok=True, mode=0o700)
        os.chmod(d, 0o700)
        _write_private(d / CA_FILE, ca_pem)  # public, but 0600 like the rest: one rule
        _write_private(d / CERT_FILE, cert.public_bytes(serialization.Encoding.PEM))
        _write_private(
            d / KEY_FILE,
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ),
        )
        if acl is not None:  # every process enforces it on its own links
            _write_private(d / ACL_FILE, (json.dumps(acl, indent=1) + "\n").encode())
    return root


@dataclass(frozen=True)
class Identity:
    """One process's identity files (``role`` is the certificate's common name)."""

    role: str
    directory: Path

    @property
    def ca(self) -> Path:
        return self.directory / CA_FILE

    @property
    def cert(self) -> Path:
        return self.directory / CERT_FILE

    @property
    def key(self) -> Path:
        return self.directory / KEY_FILE

    @property
    def acl(self) -> Path:
        return self.directory / ACL_FILE

    def check(self) -> Identity:
        for f in (self.ca, self.cert, self.key):
            if not f.is_file():
                raise SecurityError(f"--security: {f} is missing (identity {self.role!r})")
        mode = self.key.stat().st_mode & 0o077
        if mode:
            raise SecurityError(
                f"--security: {self.key} is readable by others (mode {oct(mode)}); chmod 600 it"
            )
        return self


def load_identity(path: str | Path, role: str) -> Identity:
    """The identity of ``role`` at ``path``: an identity directory (holding ``cert.pem``) or a
    lab directory holding ``<role>/``. The certificate's common name must be ``role``."""
    p = Path(path)
    if not p.is_dir():
        raise SecurityError(f"--security: {p} is not a directory")
    d = p if (p / CERT_FILE).is_file() else p / role
    ident = Identity(role, d).check()
    cn = common_name(ident.cert)
    if cn != role:
        raise SecurityError(
            f"--security: {ident.cert} is the identity of {cn!r}, not of this process ({role!r})"
        )
    return ident


def common_name(cert_file: Path) -> str:
    """The subject common name of a PEM certificate file.

    Read with the standard library's certificate decoder when it has one (every process checks
    its identity at start-up, and importing ``cryptography`` costs about 0.3 s and 17 MB per
    process, measured here), else with ``cryptography``."""
    import ssl

    decode = getattr(getattr(ssl, "_ssl", None), "_test_decode_cert", None)
    try:
        if decode is not None:
            subject = decode(str(cert_file)).get("subject", ())
            names = [v for rdn in subject for k, v in rdn if k == "commonName"]
            return str(names[0]) if names else ""
        from cryptography import x509
        from cryptography.x509.oid import NameOID

        cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
        attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        return str(attrs[0].value) if attrs else ""
    except (OSError, ValueError, ssl.SSLError) as exc:
        raise SecurityError(f"--security: cannot read the certificate {cert_file}: {exc}") from exc


RUN_MARKER = ".cbfmix-run-secrets"  # in a run's (temporary) secrets directory, not a lab's


def remove_orphaned_run_secrets(path: str | Path | None, parent_pid: int | None) -> bool:
    """Remove a run's secrets directory (one :class:`RunSecrets` made, never a lab's) once the
    launcher that owns it (``parent_pid``) is gone: a launcher killed with SIGKILL cannot
    remove them itself. ``cbfmix router`` (stopped last) calls it as it exits."""
    from cbfmix.signals import pid_alive

    if path is None or parent_pid is None:
        return False
    d = Path(path)
    if not (d / RUN_MARKER).is_file():
        return False
    if pid_alive(parent_pid):  # (a zombie counts as gone)
        return False  # the launcher is there: it removes them after the last child stopped
    shutil.rmtree(d, ignore_errors=True)
    return True


class RunSecrets:
    """A run's identities in a private temporary directory, removed by :meth:`remove` (also on
    exit through a context manager). The directory is not under the run's log or record
    directory, so nothing secret is recorded."""

    def __init__(self, roles: list[str], acl: dict | None = None):
        self.directory = Path(tempfile.mkdtemp(prefix="cbfmix-secrets-"))  # mode 0700
        atexit.register(self.remove)  # also on a path that never reaches remove()
        try:
            _write_private(self.directory / RUN_MARKER, b"")
            create_identities(self.directory, roles, acl=acl)
        except BaseException:
            self.remove()
            raise

    def identity(self, role: str) -> Identity:
        return Identity(role, self.directory / role)

    def remove(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)
        atexit.unregister(self.remove)

    def __enter__(self) -> RunSecrets:
        return self

    def __exit__(self, *exc) -> None:
        self.remove()


# ------------------------------------------------------------------ policy


@dataclass(frozen=True)
class Grant:
    """What one role may do at the router (key expressions, all under the namespace)."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()  # liveliness tokens it may declare
    watch: tuple[str, ...] = ()  # liveliness tokens it may see (subscribe, query)


def grants(
    roles: list[str], keys: Keys, *, cmd_vel_template: str = CMD_VEL_TEMPLATE
) -> dict[str, Grant]:
    """The per-role grants: everything not listed here is denied. ``cmd_vel_template`` names
    robot ``{id}``'s Twist key (the driver's output, a ROS 2 bridge's input)."""
    k = keys
    out: dict[str, Grant] = {}
    robots = sorted(i for r in roles for i in hosted_robots(r))

    def cmd_vel(i: int) -> str:
        return cmd_vel_template.replace("{id}", str(i))

    for role in roles:
        if role.startswith("agent-") or role.startswith("agents-"):
            # agent i publishes as robot i only; a host of several robots as each of them, and
            # it reads every solver message (its one inbox; it routes them to its robots)
            ids = hosted_robots(role)
            inbox = (k.host_inbox(),) if len(ids) > 1 else (k.solver("*", ids[0]), k.inbox(ids[0]))
            out[role] = Grant(
                publish=tuple(x for i in ids for x in (k.cmd(i), f"{k.ns}/agent/{i}/**")),
                subscribe=(
                    k.clock(), k.frame(), *(k.pose(i) for i in ids), *(k.human(i) for i in ids),
                    k.extra("*"), k.state("*"), *inbox, k.control(),
                ),
                tokens=tuple(k.alive("agent", i) for i in ids),
            )  # fmt: skip
        elif role == "sim":
            out[role] = Grant(
                publish=(k.truth(),),
                subscribe=(k.cmd("*"), k.control()),
                tokens=(k.alive("sim", 0),),
            )
        elif role == "mocap":
            out[role] = Grant(
                publish=(k.pose("*"), k.extra("*"), k.clock(), k.frame()),
                subscribe=(k.truth(), k.control()),
                tokens=(k.alive("mocap", 0),),
            )
        elif role == "operator":
            out[role] = Grant(
                publish=(k.human("*"),),
                subscribe=(k.clock(), k.control()),
                tokens=(k.alive("operator", 0),),
            )
        elif role == "launcher":
            out[role] = Grant(
                publish=(k.control(),),
                subscribe=(f"{k.ns}/**",),
                watch=(f"{k.ns}/alive/**",),
            )
        elif role == "driver":  # robot commands out as ROS 2 Twists (cbfmix driver)
            out[role] = Grant(
                publish=tuple(cmd_vel(i) for i in robots),
                subscribe=(k.pose("*"), k.cmd("*"), k.control()),
                tokens=(k.alive("driver", 0),),
            )
        elif role.startswith("bridge-"):  # robot i's zenoh-bridge-ros2dds: its Twists only
            out[role] = Grant(subscribe=(cmd_vel(int(role.split("-", 1)[1])),))
        elif role == "monitor":  # a lab run's observer: reads everything, sends nothing
            out[role] = Grant(
                subscribe=(f"{k.ns}/**",),
                tokens=(k.alive("monitor", 0),),
                watch=(f"{k.ns}/alive/**",),
            )
        elif role == "router":
            # the router forwards the others' messages (checked against their own grants when
            # they reached it), so the peers that link to it accept from it what they accept
            # from anyone; its identity is as powerful as the CA (docs/security.md)
            every = (f"{k.ns}/**",) + tuple(cmd_vel(i) for i in robots if "driver" in roles)
            alive = (f"{k.ns}/alive/**",)
            out[role] = Grant(publish=every, subscribe=every, tokens=alive, watch=alive)
    return out


def acl_config(roles: list[str], keys: Keys, *, cmd_vel_template: str = CMD_VEL_TEMPLATE) -> dict:
    """Zenoh's ``access_control`` section: default deny, one subject per role (the
    certificate's common name) and the rules of :func:`grants`."""
    return acl_from_grants(grants(roles, keys, cmd_vel_template=cmd_vel_template), keys.ns)


def acl_from_grants(granted: dict[str, Grant], namespace: str) -> dict:
    """The ``access_control`` section for any grants (roles are certificates' common names).

    At the router, ``ingress`` is what a session sends (puts, declarations) and ``egress`` what
    it is sent: a publisher's puts are checked on ingress, a subscriber's deliveries on egress.
    Every authenticated session may be told of any subscription (and liveliness subscription
    or query) of the run: its publishers' matching status needs it, and a peer's own interests
    must reach the router; a declaration carries no data.
    """
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    everything = [f"{namespace}/**"]  # and the granted keys outside it (the Twists)
    everything += sorted({key for g in granted.values() for key in g.publish + g.subscribe
                          if not key.startswith(namespace + "/")})  # fmt: skip

    def rule(rid: str, flows, messages, key_exprs) -> str:
        rules.append(
            {
                "id": rid,
                "permission": "allow",
                "flows": list(flows),
                "messages": list(messages),
                "key_exprs": list(key_exprs),
            }
        )
        return rid

    learn = rule(
        "learn interests",
        ["egress"],
        ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
        everything,
    )
    for role, g in granted.items():
        ids = [learn]
        if g.publish:
            ids.append(rule(f"{role} publishes", ["ingress"], ["put", "delete"], g.publish))
        if g.subscribe:
            ids.append(rule(f"{role} subscribes", ["ingress"], ["declare_subscriber"], g.subscribe))
            ids.append(rule(f"{role} receives", ["egress"], ["put", "delete"], g.subscribe))
        if g.tokens:
            ids.append(
                rule(f"{role} is alive", ["ingress"], ["liveliness_token", "reply"], g.tokens)
            )
        if g.watch:
            ids.append(
                rule(
                    f"{role} watches",
                    ["ingress"],
                    ["declare_liveliness_subscriber", "liveliness_query"],
                    g.watch,
                )
            )
            ids.append(rule(f"{role} sees", ["egress"], ["liveliness_token", "reply"], g.watch))
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ------------------------------------------------------------------ session configs


def apply(conf, identity: Identity, *, acl: dict | None = None) -> None:
    """Merge the mutual-TLS section (and, for the router, the access-control policy) into a
    Zenoh config; the endpoints must be ``tls/`` (:func:`require_tls`)."""
    tls = {
        "root_ca_certificate": str(identity.ca),
        "enable_mtls": True,
        "listen_private_key": str(identity.key),
        "listen_certificate": str(identity.cert),
        "connect_private_key": str(identity.key),
        "connect_certificate": str(identity.cert),
        "verify_name_on_connect": True,
    }
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    # no plain-TCP (or any other) link may carry the run's traffic
    conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))


def require_tls(endpoints, flag: str) -> list[str]:
    out = [str(e) for e in endpoints or []]
    for e in out:
        if not e.startswith("tls/"):
            raise SecurityError(f"{flag} {e}: a secured session uses tls/ endpoints only")
    return out


def role_of(args) -> str:
    """The identity a process command uses (from the parsed arguments)."""
    module = getattr(args, "module", None)
    if module == "cbfmix.agent.main":  # --id I or A-B (dest "robots"; "robot", "id" before)
        ids = getattr(args, "robots", None)
        if ids is None:
            rid = getattr(args, "robot", None)
            ids = (rid if rid is not None else args.id,)
        return agent_role(ids[0]) if len(ids) == 1 else host_role(ids[0], ids[-1])
    if module in MODULE_ROLES:
        return MODULE_ROLES[module]
    raise SecurityError(f"--security: {module} has no identity role yet (run it with --insecure)")


def mode_line(identity: Identity | None) -> str:
    """Which mode a process runs in, for its start-up line (nothing secret in it)."""
    if identity is None:
        return (
            "INSECURE: unauthenticated Zenoh links, no access control; anyone who reaches its"
            " endpoints can publish on any key (use --security DIR)"
        )
    return f"secured: mutual TLS as {identity.role!r} (CA {identity.ca})"


def announce(name: str, identity: Identity | None) -> None:
    """The start-up line that says which mode the process runs in."""
    print(f"{name}: {mode_line(identity)}", file=sys.stderr, flush=True)


def add_security_arguments(p, *, default_secure: bool = False) -> None:
    """``--security PATH`` and ``--insecure`` (mutually exclusive)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--security",
        default=None,
        metavar="DIR",
        help="identities (cbfmix identities DIR): mutual TLS as this process's role;"
        " DIR is the lab directory or this process's own identity directory",
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP without authentication or access control"
        + (" (the default is a secured run with per-run identities)" if default_secure else
           " (the default without --security; said loudly at start-up)"),
    )  # fmt: skip


DEFAULT_TLS_HUB = "tls/127.0.0.1:7447"
DEFAULT_TLS_ANY = "tls/127.0.0.1:0"  # a peer's own listener: an ephemeral port


def load_policy(ident: Identity) -> dict:
    """The run's access policy beside an identity (``acl.json``): default deny, or an error."""
    if not ident.acl.is_file():
        raise SecurityError(f"--security: {ident.acl} is missing (the run's access policy)")
    try:
        acl = json.loads(ident.acl.read_text())
    except (OSError, ValueError) as exc:
        raise SecurityError(f"--security: cannot read {ident.acl}: {exc}") from exc
    if (
        not isinstance(acl, dict)
        or acl.get("default_permission") != "deny"
        or not acl.get("enabled")
    ):
        raise SecurityError(f"--security: {ident.acl} is not an enabled default-deny policy")
    return acl


def _endpoints(conf, field: str, mode: str) -> list[str]:
    value = json.loads(conf.get_json(f"{field}/endpoints") or "[]")
    if isinstance(value, dict):  # per-mode form: {router: [...], peer: [...], client: [...]}
        value = value.get(mode, [])
    return [str(e) for e in value or []]


def _secure(conf, args, ident: Identity, *, default_connect, default_listen) -> list[str]:
    """TLS endpoints only (explicit tcp/ ones are refused, the defaults become tls/), the
    identity and the policy merged into conf; returns the listen endpoints."""
    mode = json.loads(conf.get_json("mode"))
    if getattr(args, "zenoh_config", None) is not None:
        connect = require_tls(
            _endpoints(conf, "connect", mode), "connect endpoint in --zenoh-config"
        )
        listen = require_tls(_endpoints(conf, "listen", mode), "listen endpoint in --zenoh-config")
    else:
        connect = require_tls(args.connect or default_connect, "--connect")
        listen = [] if mode == "client" else require_tls(args.listen or default_listen, "--listen")
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        if mode != "client":
            conf.insert_json5("listen/endpoints", json.dumps(listen))
    apply(conf, ident, acl=load_policy(ident))
    return listen


def secure_session(conf, args, *, name: str | None = None):
    """The security hook of :func:`cbfmix.transport.session_config`: with ``--security`` every
    link of the process is mutual TLS as its role (default router ``tls/127.0.0.1:7447``) and
    the process enforces the run's policy on its own links (so a direct peer link is checked
    by the receiving end like a link to the router). Without ``--listen`` (or a config file)
    the process is a client of the router; with it, a peer listening there. Without
    ``--security`` it stays as it was and says loudly that it is insecure. Prints the mode
    line; returns conf."""
    path = getattr(args, "security", None)
    if path is None:
        try:
            label = name or f"cbfmix {role_of(args)}"
        except SecurityError:  # a command without a role of its own: its module's name
            label = name or f"cbfmix {str(getattr(args, 'module', '')).rsplit('.', 1)[-1]}"
        announce(label, None)
        return conf
    role = role_of(args)
    label = name or f"cbfmix {role}"
    ident = load_identity(path, role)
    mode = json.loads(conf.get_json("mode"))
    if getattr(args, "zenoh_config", None) is None and not args.listen and mode == "peer":
        # no listener asked for: a client of the router. Across a lab's machines peers would
        # mesh on addresses the others cannot reach, and the router does not forward between
        # peers; the swarm asks for listeners where it links peers directly.
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/gossip/enabled", "false")
        if not getattr(args, "no_lowlatency", False):  # as the router's end of the link
            conf.insert_json5("transport/unicast/lowlatency", "true")
            conf.insert_json5("transport/unicast/qos/enabled", "false")
    _secure(conf, args, ident, default_connect=[DEFAULT_TLS_HUB], default_listen=[DEFAULT_TLS_ANY])
    announce(label, ident)
    return conf


def secure_router(conf, args, listen: list[str]) -> tuple[list[str], Identity | None]:
    """The router's side of :func:`secure_session` (default listener ``tls/127.0.0.1:7447``).
    Returns the listen endpoints and the identity (None: insecure); the router's "listening
    on" line says the mode (:func:`mode_line`)."""
    path = getattr(args, "security", None)
    if path is None:
        return listen, None
    ident = load_identity(path, "router")
    listen = _secure(conf, args, ident, default_connect=[], default_listen=[DEFAULT_TLS_HUB])
    return listen, ident

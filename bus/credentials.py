"""Who may join a run (docs/security.md "What it is made of"): per-run identities (their access
rules: ``bus.zconfig.run_access_control``), their JSON files, the router's user/password dictionary
and, with TLS, the run's two certificate authorities (ECDSA P-256 via ``cryptography``)."""

from __future__ import annotations

import datetime
import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from bus.keys import check_agent_id, check_run_id

__all__ = ["ROLES", "FORMAT", "Tls", "Identity", "RunCredentials", "CredentialsError", "user_name",
           "load_identity", "private_dir", "write_private", "CERT_VALID_DAYS"]

ROLES = ("world", "agent", "observer")
FORMAT = "auvswarm-credentials-1"
CERT_VALID_DAYS = 30
_PASSWORD_BYTES = 24


class CredentialsError(ValueError):
    """A credentials file or directory that cannot be used; the message names the field,
    the expected and the found value."""


def user_name(role: str, agent: int | None = None) -> str:
    """The user name of an identity: ``world``, ``agent-<k>``, ``observer``."""
    if role == "agent":
        return f"agent-{check_agent_id(agent)}"
    if role in ("world", "observer"):
        return role
    raise ValueError(f"role: expected one of {', '.join(ROLES)}, found {role!r}")


@dataclass(frozen=True, slots=True)
class Tls:
    """PEM text: ``ca`` is the authority that must have signed the *peer's* certificate
    (a client: the world CA; the world: the client CA); ``cert`` and ``key`` are this
    identity's own certificate and private key."""

    ca: str
    cert: str
    key: str


@dataclass(frozen=True, slots=True)
class Identity:
    """One identity of run ``run``: ``role`` (``ROLES``), ``agent`` (the agent id, for the
    ``agent`` role only), ``user`` and ``password``, and ``tls`` material when the run uses
    mutual TLS."""

    run: str
    role: str
    agent: int | None
    user: str
    password: str
    tls: Tls | None = None

    def __post_init__(self) -> None:
        check_run_id(self.run)
        if self.role not in ROLES:
            raise CredentialsError(f"role: expected one of {', '.join(ROLES)}, found {self.role!r}")
        if (self.agent is not None) != (self.role == "agent"):
            raise CredentialsError(f"agent: expected an agent id exactly for the agent role, found {self.agent!r} "
                                   f"for role {self.role!r}")
        if self.user != user_name(self.role, self.agent):
            raise CredentialsError(f"user: expected {user_name(self.role, self.agent)!r}, found {self.user!r}")
        pw = self.password
        if not isinstance(pw, str) or not 16 <= len(pw) <= 256 or ":" in pw or not pw.isprintable() or " " in pw:
            found = f"{len(pw)} characters" if isinstance(pw, str) else repr(pw)
            if isinstance(pw, str) and 16 <= len(pw) <= 256:
                found += " with ':', a space or a control character"
            raise CredentialsError(f"password: expected 16-256 printable characters without ':' or spaces, "
                                   f"found {found}")

    def describe(self) -> str:
        """``agent 3 of run R`` / ``the observer of run R``."""
        who = f"agent {self.agent}" if self.role == "agent" else f"the {self.role}"
        return f"{who} of run {self.run!r}"

    def to_json(self) -> str:
        doc = {"format": FORMAT, "run": self.run, "role": self.role, "agent": self.agent, "user": self.user,
               "password": self.password}
        if self.tls is not None:
            doc["tls"] = {"ca": self.tls.ca, "cert": self.tls.cert, "key": self.tls.key}
        return json.dumps(doc, indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str, source: str = "credentials") -> "Identity":
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise CredentialsError(f"{source}: expected a JSON credentials file, found invalid JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise CredentialsError(f"{source}: format: expected {FORMAT!r}, found {found!r}")
        for key, typ in (("run", str), ("role", str), ("user", str), ("password", str)):
            if not isinstance(doc.get(key), typ):
                raise CredentialsError(f"{source}: {key}: expected a string, found {doc.get(key)!r}")
        agent = doc.get("agent")
        if agent is not None and type(agent) is not int:
            raise CredentialsError(f"{source}: agent: expected an integer or null, found {agent!r}")
        tls = doc.get("tls")
        if tls is not None:
            if not isinstance(tls, dict) or not all(isinstance(tls.get(k), str) and "-----BEGIN" in tls[k]
                                                    for k in ("ca", "cert", "key")):
                raise CredentialsError(f"{source}: tls: expected PEM text under ca, cert and key, found "
                                       f"{sorted(tls) if isinstance(tls, dict) else tls!r}")
            tls = Tls(tls["ca"], tls["cert"], tls["key"])
        try:
            return cls(run=doc["run"], role=doc["role"], agent=agent, user=doc["user"], password=doc["password"],
                       tls=tls)
        except ValueError as exc:
            raise CredentialsError(f"{source}: {exc}") from None


def load_identity(path: str | os.PathLike) -> Identity:
    """Read an identity file (``CredentialsError`` naming what is wrong)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise CredentialsError(f"credentials: expected a readable credentials file, found {exc.strerror.lower()}: "
                               f"{str(p)!r}") from None
    return Identity.from_json(text, source=f"credentials {str(p)!r}")


def private_dir(path: str | os.PathLike) -> Path:
    """``path`` as a directory only its owner can enter: created with mode 0700, or an
    existing one that grants nothing to group and others (``CredentialsError`` otherwise)."""
    p = Path(path)
    try:
        p.mkdir(mode=0o700, parents=True, exist_ok=True)
        mode = stat.S_IMODE(p.stat().st_mode)
    except OSError as exc:
        raise CredentialsError(f"credentials: expected a directory that can be created, found {exc}") from None
    if not p.is_dir():
        raise CredentialsError(f"credentials: expected a directory, found a file: {str(p)!r}")
    if mode & 0o077:
        raise CredentialsError(f"credentials: expected a directory only its owner can read (mode 0700), found "
                               f"mode {mode:04o}: {str(p)!r}")
    return p


def write_private(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` with mode 0600 (created so, never readable by others in
    between; an existing file is replaced)."""
    p = Path(path)
    tmp = p.with_name(p.name + f".{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


@dataclass(frozen=True, slots=True)
class RunCredentials:
    """Every identity of one run (``make``), the router's dictionary and the join files."""

    run: str
    world: Identity
    agents: tuple[Identity, ...]
    observer: Identity

    @property
    def tls(self) -> bool:
        return self.world.tls is not None

    @classmethod
    def make(cls, run: str, n: int, *, tls: bool = False) -> "RunCredentials":
        """Fresh identities for run ``run`` with ``n`` agents (passwords from ``secrets``);
        ``tls``: also the two run CAs and a certificate per identity."""
        check_run_id(run)
        if type(n) is not int or n < 1:
            raise ValueError(f"n: expected int >= 1, found {n!r}")
        roles = [("world", None), *(("agent", k) for k in range(n)), ("observer", None)]
        material = _tls_material([user_name(r, k) for r, k in roles]) if tls else {}
        ids = [Identity(run=run, role=r, agent=k, user=user_name(r, k), password=secrets.token_urlsafe(_PASSWORD_BYTES),
                        tls=material.get(user_name(r, k))) for r, k in roles]
        return cls(run=run, world=ids[0], agents=tuple(ids[1:-1]), observer=ids[-1])

    def all(self) -> tuple[Identity, ...]:
        return (self.world, *self.agents, self.observer)

    def dictionary(self) -> str:
        """The router's ``transport/auth/usrpwd/dictionary_file``: one ``user:password`` per line."""
        return "".join(f"{i.user}:{i.password}\n" for i in self.all())

    def write_join_files(self, directory: str | os.PathLike) -> dict[str, Path]:
        """One file per agent identity (``agent-<k>.json``) and ``observer.json`` in
        ``directory`` (``private_dir``); the world's own identity is not among them.
        Returns {user name: path}."""
        d = private_dir(directory)
        return {i.user: write_private(d / f"{i.user}.json", i.to_json()) for i in (*self.agents, self.observer)}


def _tls_material(users: list[str]) -> dict[str, Tls]:
    """A world CA that signs only the ``world`` certificate, a client CA the others' (their keys never written)."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # declared in pyproject.toml; said plainly if it is missing anyway
        raise CredentialsError("--tls: expected the 'cryptography' package to make the run's certificates, "
                               "found it not installed (pip install cryptography)") from None

    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=CERT_VALID_DAYS)

    def pem_key(k) -> str:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption()).decode()

    def pem_cert(c) -> str:
        return c.public_bytes(serialization.Encoding.PEM).decode()

    def usage(ca: bool):
        return x509.KeyUsage(digital_signature=True, key_cert_sign=ca, crl_sign=ca, content_commitment=False,
                             key_encipherment=False, data_encipherment=False, key_agreement=False,
                             encipher_only=False, decipher_only=False)

    def certificate(cn: str, ca_key=None, ca_cert=None, server: bool = False):
        """A CA's self-signed certificate (no ``ca_cert``), or a leaf signed by ``ca_key``."""
        key = ec.generate_private_key(ec.SECP256R1())
        ca = ca_cert is None
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
        b = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject if ca else ca_cert.subject)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(start).not_valid_after(end)
             .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
             .add_extension(usage(ca), critical=True))
        if ca:
            return key, b.add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                                        critical=False).sign(key, hashes.SHA256())
        eku = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        b = (b.add_extension(x509.ExtendedKeyUsage([eku]), critical=False)
             .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
        return key, b.sign(ca_key, hashes.SHA256())

    world_ca_key, world_ca = certificate("auvswarm run world CA")
    client_ca_key, client_ca = certificate("auvswarm run client CA")
    out: dict[str, Tls] = {}
    for user in users:
        server = user == "world"  # the world's certificate by the world CA, the others' by the client CA
        k, c = certificate(user, *((world_ca_key, world_ca) if server else (client_ca_key, client_ca)), server)
        out[user] = Tls(ca=pem_cert(client_ca if server else world_ca), cert=pem_cert(c), key=pem_key(k))
    return out

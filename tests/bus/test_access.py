"""The run's identities and access rules (``bus.credentials``, ``bus.zconfig.run_access_control``)
on real Zenoh sessions on loopback: who is refused at connect, and what each identity may
publish, receive, declare and query (README *Security*)."""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
import threading
import time

import pytest
import zenoh

from bus import session as S, zconfig as Z
from bus.credentials import CredentialsError, Identity, RunCredentials, load_identity, private_dir, write_private
from bus.keys import RunKeys

RUN = "acl"
N = 3
K = RunKeys(RUN)
SETTLE_S = 0.4  # declarations propagate to the router


def test_identity_files_are_private_and_round_trip(tmp_path):
    creds = RunCredentials.make(RUN, N)
    files = creds.write_join_files(tmp_path / "join")
    assert sorted(files) == ["agent-0", "agent-1", "agent-2", "observer"]  # not the world's
    assert stat.S_IMODE((tmp_path / "join").stat().st_mode) == 0o700
    for user, path in files.items():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        ident = load_identity(path)
        assert ident.user == user and ident.run == RUN and ident.tls is None
    assert load_identity(files["agent-2"]) == creds.agents[2]
    passwords = {i.password for i in creds.all()}
    assert len(passwords) == N + 2 and all(len(p) >= 32 for p in passwords)
    assert creds.dictionary().splitlines()[1] == f"agent-0:{creds.agents[0].password}"
    assert RunCredentials.make(RUN, N).agents[0].password != creds.agents[0].password


def test_bad_credentials_are_named(tmp_path):
    open_dir = tmp_path / "open"
    open_dir.mkdir(mode=0o755)
    os.chmod(open_dir, 0o755)
    with pytest.raises(CredentialsError, match=r"^credentials: expected a directory only its owner can read "
                                               r"\(mode 0700\), found mode 0755: "):
        private_dir(open_dir)
    with pytest.raises(CredentialsError, match=r"^credentials: expected a readable credentials file, found no such "
                                               r"file or directory: "):
        load_identity(tmp_path / "missing.json")
    bad = write_private(tmp_path / "bad.json", "{not json")
    with pytest.raises(CredentialsError, match=r"^credentials '.*bad.json': expected a JSON credentials file, "
                                               r"found invalid JSON"):
        load_identity(bad)
    doc = json.loads(RunCredentials.make(RUN, 1).agents[0].to_json())
    for field, value, message in [
        ("format", "v0", r"format: expected 'auvswarm-credentials-1', found 'v0'"),
        ("user", "agent-7", r"user: expected 'agent-0', found 'agent-7'"),
        ("password", "short", r"password: expected 16-256 printable characters without ':' or spaces, found 5 "
                              r"characters"),
        ("agent", "0", r"agent: expected an integer or null, found '0'"),
    ]:
        path = write_private(tmp_path / f"{field}.json", json.dumps({**doc, field: value}))
        with pytest.raises(CredentialsError, match=message):
            load_identity(path)


def test_tls_certificates_chain_to_the_two_run_authorities():
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    creds = RunCredentials.make(RUN, 2, tls=True)
    world_ca = x509.load_pem_x509_certificate(creds.agents[0].tls.ca.encode())  # what clients trust
    client_ca = x509.load_pem_x509_certificate(creds.world.tls.ca.encode())  # what the world trusts
    assert world_ca.subject != client_ca.subject
    for ident, ca in [(creds.world, world_ca), (creds.agents[1], client_ca), (creds.observer, client_ca)]:
        cert = x509.load_pem_x509_certificate(ident.tls.cert.encode())
        assert cert.version == x509.Version.v3
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == ident.user
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        other = client_ca if ca is world_ca else world_ca
        with pytest.raises(Exception):  # signed by one authority, not by the other
            other.public_key().verify(cert.signature, cert.tbs_certificate_bytes,
                                      ec.ECDSA(cert.signature_hash_algorithm))


def test_every_security_config_is_accepted_by_zenoh(tmp_path):
    """Zenoh refuses unknown keys when a config is built: build each one we use."""
    for tls in (False, True):
        creds = RunCredentials.make(RUN, N, tls=tls)
        ep = "tls/127.0.0.1:1" if tls else "tcp/127.0.0.1:1"
        auth = Z.RouterAuth(creds.world, str(tmp_path / "users.txt"), Z.run_access_control(RUN, N, tls=tls))
        cfg = Z.router_config(listen=[ep, Z.unix_endpoint(tmp_path / "w.sock")], auth=auth, low_latency=True)
        assert json.loads(cfg.get_json("access_control"))["default_permission"] == "deny"
        for ident in (creds.agents[0], creds.observer):
            c = Z.client_config(connect=[ep], identity=ident, low_latency=True)
            assert json.loads(c.get_json("transport/auth/usrpwd/user")) == ident.user
        zenoh.Config.from_json5(json.dumps({"access_control": Z.run_access_control(RUN, N, tls=tls)}))
    with pytest.raises(ValueError, match=r"^listen: expected tls/HOST:PORT endpoints with TLS credentials, "
                                         r"found 'tcp/127.0.0.1:1'$"):
        Z.router_config(listen=["tcp/127.0.0.1:1"], auth=auth)
    with pytest.raises(TypeError, match="auth"):  # an open router is never the default: auth=None is spelled out
        Z.router_config(listen=["tcp/127.0.0.1:1"])
    with pytest.raises(TypeError, match="identity"):
        Z.client_config(connect=["tcp/127.0.0.1:1"])
    plain = RunCredentials.make(RUN, 1).agents[0]
    with pytest.raises(ValueError, match=r"^connect: expected TLS credentials for the endpoint 'tls/127.0.0.1:1', "
                                         r"found credentials without TLS$"):
        Z.client_config(connect=["tls/127.0.0.1:1"], identity=plain)


# --- real sessions --------------------------------------------------------------------------


@contextlib.contextmanager
def secured_world(tls: bool = False):
    """A router with the run's rules (as the world's), its mailbox of every remote put in the
    run and every liveliness change, a config queryable and the world's token."""
    creds = RunCredentials.make(RUN, N, tls=tls)
    d = tempfile.mkdtemp(prefix="auvswarm-acl-")
    users = write_private(os.path.join(d, "users.txt"), creds.dictionary())
    port = Z.free_port()
    ep = f"tls/127.0.0.1:{port}" if tls else Z.loopback_endpoint(port)
    unix = Z.unix_endpoint(os.path.join(d, "w.sock"))
    auth = Z.RouterAuth(creds.world, str(users), Z.run_access_control(RUN, N, tls=tls))
    try:
        with S.open_session(Z.router_config(listen=[ep, unix], auth=auth)) as world:
            mail = S.Mailbox()
            with S.subscribe_into(world, K.all, mail, remote_only=True), \
                    S.subscribe_into(world, "auvswarm/v1/other/**", mail, remote_only=True), \
                    S.watch_liveliness_into(world, K.alive_all, mail), \
                    S.ConfigServer(world, K.config, b"the world's config"), \
                    S.declare_alive(world, K.alive_world):
                yield creds, ep, unix, world, mail
    finally:
        import shutil

        shutil.rmtree(d, ignore_errors=True)


def client(ep: str, ident: Identity | None, **kw):
    return S.open_session(Z.client_config(connect=[ep], identity=ident), retry_s=kw.get("retry_s", 0.0))


def collect(session, key_expr: str) -> list[str]:
    got: list[str] = []
    session.declare_subscriber(key_expr, lambda s: got.append(f"{s.key_expr}={s.payload.to_bytes().decode()}"))
    return got


def heard(mail: S.Mailbox, wait_s: float = SETTLE_S) -> set[str]:
    """Everything the world's router heard within ``wait_s`` s (its own token aside)."""
    out = set()
    items: list = []
    deadline = time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0:
        items += mail.get(left)
    for item in items:
        if item.key == K.alive_world:
            continue
        out.add(f"{item.key}={item.payload.decode()}" if type(item) is S.Received else
                f"token {item.key} {'up' if item.alive else 'down'}")
    return out


_PUBLISHERS: list = []


def send(session, key: str, payload: bytes) -> None:
    """Put through a declared publisher (as agents and the world do), kept for the test:
    one undeclared at once may take its last put with it."""
    pub = S.command_publisher(session, key)
    pub.put_bytes(payload)
    _PUBLISHERS.append(pub)


def query(session, key: str) -> list[bytes]:
    # the answer of the one reachable queryable ends the get: the bound only matters if none is.
    # Remote queryables only: a session's own queryable (the agent's forged one below) answers
    # its own gets inside the session, never over the router, which is what is under test
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=30.0, allowed_destination=zenoh.Locality.REMOTE)
            if r.ok is not None]


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_sessions_without_or_with_wrong_credentials_are_refused():
    with secured_world() as (creds, ep, unix, _world, _mail):
        a1 = creds.agents[1]
        wrong = Identity(RUN, "agent", 1, "agent-1", "x" * 32)
        other_run = RunCredentials.make("other", N).agents[1]
        for ident in (None, wrong, other_run):
            for where in (ep, unix):
                with pytest.raises(S.SessionError):
                    with client(where, ident):
                        pass
        with client(ep, a1), client(unix, creds.observer):  # and the right ones are let in
            pass


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_agent_reaches_only_its_own_keys():
    with secured_world() as (creds, ep, unix, world, mail):
        with client(ep, creds.agents[1]) as a1:
            got = collect(a1, K.obs(0)), collect(a1, K.obs(1)), collect(a1, K.stop), collect(a1, K.all)
            tokens = [a1.liveliness().declare_token(K.alive(0)),  # not its token
                      a1.liveliness().declare_token(K.alive(1))]
            forged = a1.declare_queryable(K.config, lambda q: q.reply(K.config, b"forged config"))
            time.sleep(SETTLE_S)
            for key in (K.obs(0), K.obs(1), K.obs(2), K.stop, "auvswarm/v1/other/obs/1"):
                send(world, key, b"w")
            for key in (K.cmd(0), K.pkt(0), K.cmd(1), K.pkt(1), K.hello(1), K.bye(1), K.stop, K.obs(1),
                        K.hello(0), "auvswarm/v1/other/cmd/1"):
                send(a1, key, b"a1")
            assert heard(mail) == {f"token {K.alive(1)} up", f"{K.cmd(1)}=a1", f"{K.pkt(1)}=a1",
                                   f"{K.hello(1)}=a1", f"{K.bye(1)}=a1"}
            received = {x for g in got for x in g if x.endswith("=w")}
            assert received == {f"{K.obs(1)}=w", f"{K.stop}=w"}
            assert query(a1, K.config) == [b"the world's config"]
            with client(unix, creds.observer) as ob:
                assert query(ob, K.config) == [b"the world's config"]  # the forged queryable is not reachable
            del tokens, forged


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_observer_reads_everything_of_its_run_and_publishes_nothing():
    with secured_world() as (creds, ep, unix, world, mail):
        with client(ep, creds.observer) as ob, client(unix, creds.agents[2]) as a2:
            got = collect(ob, K.all)
            tokens: list[str] = []
            ob.liveliness().declare_subscriber(K.alive_all, lambda s: tokens.append(f"{s.key_expr} {s.kind}"),
                                               history=True)
            held = [ob.liveliness().declare_token(K.alive(0)), a2.liveliness().declare_token(K.alive(2))]
            time.sleep(SETTLE_S)
            for key in (K.obs(0), K.obs(2), K.start, K.stop, "auvswarm/v1/other/obs/0"):
                send(world, key, b"w")
            send(a2, K.cmd(2), b"a2")
            for key in (K.cmd(0), K.stop, K.obs(1)):
                send(ob, key, b"ob")
            assert heard(mail) == {f"token {K.alive(2)} up", f"{K.cmd(2)}=a2"}
            remote = [x for x in got if not x.endswith("=ob")]
            assert sorted(remote) == sorted([f"{K.obs(0)}=w", f"{K.obs(2)}=w", f"{K.start}=w", f"{K.stop}=w",
                                             f"{K.cmd(2)}=a2"])
            assert any(t.startswith(K.alive_world) for t in tokens) and any(t.startswith(K.alive(2)) for t in tokens)
            del held


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_mutual_tls_binds_each_password_to_its_certificate():
    import dataclasses

    with secured_world(tls=True) as (creds, ep, unix, world, mail):
        a0, a1 = creds.agents[0], creds.agents[1]
        no_cert = dataclasses.replace(a0, tls=dataclasses.replace(a0.tls, cert="", key=""))
        for ident in (None, no_cert, dataclasses.replace(a0, password="y" * 32)):
            with pytest.raises((S.SessionError, ValueError)):
                with client(ep, ident):
                    pass
        with pytest.raises(S.SessionError):  # a plain TCP client finds no TCP listener at all
            with client(ep.replace("tls/", "tcp/"), RunCredentials.make(RUN, N).agents[0]):
                pass
        mixed = dataclasses.replace(a1, tls=a0.tls)  # agent 1's password, agent 0's certificate
        with client(ep, a0) as s0, client(ep, mixed) as s_mixed, client(unix, a1) as s1_unix:
            time.sleep(SETTLE_S)
            send(s0, K.cmd(0), b"a0")
            for key in (K.cmd(0), K.cmd(1)):
                send(s_mixed, key, b"mixed")
            send(s1_unix, K.cmd(1), b"a1")
            assert heard(mail) == {f"{K.cmd(0)}=a0", f"{K.cmd(1)}=a1"}


def test_mailbox_bounds_the_messages_waiting_per_key():
    m = S.Mailbox(max_pending_per_key=3)
    for i in range(10):
        m.put(S.Received("k/flood", b"%d" % i))
    m.put(S.Received("k/other", b"x"))
    m.put(S.LivelinessEvent("k/alive/1", True))
    assert m.dropped == {"k/flood": 7} and m.dropped_total == 7
    got = m.get()
    assert [r.payload for r in got[:3]] == [b"0", b"1", b"2"] and len(got) == 5
    m.put(S.Received("k/flood", b"again"))  # taking them freed the slots
    assert [r.payload for r in m.get()] == [b"again"] and m.dropped_total == 7
    with pytest.raises(ValueError, match=r"^max_pending_per_key: expected int >= 1 or None, found 0$"):
        S.Mailbox(max_pending_per_key=0)


def test_mailbox_bound_holds_under_concurrent_producers():
    m = S.Mailbox(max_pending_per_key=50)

    def flood():
        for i in range(5000):
            m.put(S.Received("k/flood", b"."))

    threads = [threading.Thread(target=flood) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(m) == 50 and m.dropped_total == 4 * 5000 - 50

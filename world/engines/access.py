"""Who may join a Zenoh run and do what (docs/security.md "What it is made of": the identities,
the private directory, the password dictionary, the access rules). The private directory also
holds the Unix-domain socket of the agents the world spawns."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from bus.credentials import CredentialsError, RunCredentials, user_name, write_private
from bus.zconfig import RouterAuth, run_access_control
from world.errors import EngineError


@dataclass(frozen=True)
class RunAccess:
    """``private``: the run's private directory; ``agent_files``: agent id -> its identity
    file there (None without authentication); ``auth``: the router's (None: none, only for
    the benchmark); ``security``: ``"usrpwd"``, ``"tls"`` or ``"none"``."""

    private: str
    agent_files: dict[int, Path] | None
    auth: RouterAuth | None
    security: str

    def describe(self) -> str:
        mode = {"none": "NO authentication (benchmark)", "tls": "mutual TLS + passwords"}.get(self.security, "passwords")
        return f"{mode}, access control {'off' if self.auth is None else 'on'}"


@contextlib.contextmanager
def run_access(run_id: str, n: int, *, tls: bool, credentials_dir: str | Path | None,
               insecure: bool) -> Iterator[RunAccess]:
    """The identities and the router's admission of run ``run_id`` with ``n`` agents for the
    time of the ``with`` block; ``credentials_dir``: also write the join files of remote
    agents and observers there (``agent-<k>.json``, ``observer.json``; a 0700 directory)."""
    private = tempfile.mkdtemp(prefix="auvswarm-")
    try:
        try:
            creds = RunCredentials.make(run_id, n, tls=tls)
            files = creds.write_join_files(private)
            dictionary = write_private(os.path.join(private, "users.txt"), creds.dictionary())
            if credentials_dir is not None:
                written = creds.write_join_files(credentials_dir)
                print(f"world: join files for run {run_id} in {credentials_dir}: "
                      f"{', '.join(p.name for p in written.values())}", file=sys.stderr, flush=True)
        except CredentialsError as exc:
            raise EngineError(f"--{exc}") from None
        if insecure:
            yield RunAccess(private, None, None, "none")
        else:
            auth = RouterAuth(world=creds.world, dictionary_file=str(dictionary),
                              access_control=run_access_control(run_id, n, tls=tls))
            yield RunAccess(private, {k: files[user_name("agent", k)] for k in range(n)}, auth,
                            "tls" if tls else "usrpwd")
    finally:
        shutil.rmtree(private, ignore_errors=True)

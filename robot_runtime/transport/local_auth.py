"""This account's credential for the built-in link: on one machine, another local account cannot
command the robot (``docs/deploy.md``, "One machine").

A loopback TCP or UDP port is open to every account of the machine.  So a session without a
``--zenoh-config`` file authenticates with zenoh's user/password, using a secret that only this
account can read: ``$XDG_STATE_HOME/robot-runtime/local-auth`` (default
``~/.local/state/robot-runtime/local-auth``), one ``local:<secret>`` line, made on first use
with mode 0600 in a 0700 folder.  Body, brain, dashboard and the service commands of one account
read the same file, so they meet; a process of another account has another file (or none) and
its link is refused in the handshake.  Both sides check each other: a brain does not talk to a
"body" that cannot show the secret either.

The file serves both as the body's user/password dictionary and as the connecting sides'
credential.  A file that other accounts could read or write is refused (``chmod 600`` it).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from robot_runtime.errors import ConfigError

#: The user name of the credential (one per account: the file is what differs).
LOCAL_USER = "local"
#: The file's name inside ``$XDG_STATE_HOME/robot-runtime``.
FILE_NAME = "local-auth"
_PRIVATE_FILE = 0o600
_PRIVATE_DIR = 0o700


@dataclass(frozen=True, slots=True)
class LocalCredential:
    """This account's credential.

    Attributes:
        path: the file (``local:<secret>``), also the body's zenoh ``dictionary_file``.
        user: the user name (:data:`LOCAL_USER`).
        password: the secret.
    """

    path: Path
    user: str
    password: str

    def zenoh_settings(self) -> dict[str, str]:
        """The zenoh config keys that make a session present and require this credential."""
        return {
            "transport/auth/usrpwd/user": self.user,
            "transport/auth/usrpwd/password": self.password,
            "transport/auth/usrpwd/dictionary_file": str(self.path),
        }


def credential_path(environ: Mapping[str, str] | None = None) -> Path:
    """Where this account's credential lives: ``$XDG_STATE_HOME/robot-runtime/local-auth``,
    ``XDG_STATE_HOME`` defaulting to ``~/.local/state``."""
    env = os.environ if environ is None else environ
    state = env.get("XDG_STATE_HOME") or ""
    base = (
        Path(state)
        if os.path.isabs(state)
        else Path(env.get("HOME") or Path.home()) / ".local/state"
    )
    return base / "robot-runtime" / FILE_NAME


def local_credential(path: Path | None = None) -> LocalCredential:
    """Read this account's credential, making it on first use (atomically: processes started
    together all end up with the same one).

    Args:
        path: the file (default :func:`credential_path`).

    Raises:
        ConfigError: naming the file: it cannot be made or read, it is readable or writable by
            other accounts, it belongs to another account, or it is not one ``local:<secret>``
            line.
    """
    path = credential_path() if path is None else path
    try:
        _make(path)
        info = path.stat()
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(
            str(path), "", None, f"cannot make or read this account's link credential: {exc}"
        ) from None
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise ConfigError(
            str(path),
            "",
            None,
            f"other accounts may read or write this link credential (mode {mode:04o}): "
            f"chmod 600 {path}",
        )
    uid = os.geteuid()
    if info.st_uid != uid and uid != 0:
        raise ConfigError(
            str(path), "", None, f"belongs to uid {info.st_uid}, not to this account ({uid})"
        )
    user, sep, password = text.strip().partition(":")
    if user != LOCAL_USER or not sep or not password or any(c.isspace() for c in password):
        raise ConfigError(str(path), "", None, f"not one '{LOCAL_USER}:<secret>' line")
    return LocalCredential(path, user, password)


def _make(path: Path) -> None:
    """Write a new secret to ``path`` unless it exists: into a private temporary file first,
    then linked into place (``link`` never replaces an existing file)."""
    if path.exists():
        return
    path.parent.mkdir(mode=_PRIVATE_DIR, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, _PRIVATE_FILE)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(f"{LOCAL_USER}:{secrets.token_urlsafe(32)}\n")
        with contextlib.suppress(FileExistsError):  # another process was first: use its
            os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)

"""Ed25519 signing keys as PEM files: generate, load, identify.

A key pair named ``NAME`` lives in two files::

    NAME.key   the private key, PEM PKCS#8, unencrypted, mode 0600 (keep it secret)
    NAME.pub   the public key, PEM SubjectPublicKeyInfo (hand it to whoever must trust NAME)

PEM carries no comment field, so the signer's name is the file name; the signer also
writes it into every statement it signs (:mod:`policylib.trust.statement`). A key is
identified by :func:`key_id`, a short hash of its raw public bytes.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import stat
from pathlib import Path

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.asymmetric.types import PrivateKeyTypes

from policylib.errors import ConfigError

logger = logging.getLogger(__name__)

#: Signer names: one file-name-safe word (also the key files' stem).
SIGNER_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: Suffix of private key files.
PRIVATE_SUFFIX = ".key"
#: Suffix of public key files.
PUBLIC_SUFFIX = ".pub"
#: Prefix of every key id.
KEY_ID_PREFIX = "ed25519:"
#: Key ids: the prefix and the first 16 hex characters of the SHA-256 of the raw public key.
KEY_ID_PATTERN = re.compile(r"^ed25519:[0-9a-f]{16}$")
#: Largest key file read (a PEM Ed25519 key is about 120 bytes).
MAX_KEY_FILE = 16 * 1024


def validate_signer(name: object) -> str:
    """Return ``name`` if it is a valid signer name.

    :param name: the candidate name.
    :raises ConfigError: not a string matching :data:`SIGNER_PATTERN`.
    :return: ``name``.
    """
    if not isinstance(name, str) or not SIGNER_PATTERN.fullmatch(name):
        raise ConfigError(f"invalid signer name {name!r}: must match {SIGNER_PATTERN.pattern}")
    return name


def key_id(public_key: Ed25519PublicKey | Ed25519PrivateKey) -> str:
    """The id of a key: ``ed25519:`` and 16 hex characters of the SHA-256 of its raw public bytes.

    :param public_key: a public key (or a private key, whose public half is used).
    :return: the key id, e.g. ``ed25519:3f2a9c0d5e6b7a81``.
    """
    if isinstance(public_key, Ed25519PrivateKey):
        public_key = public_key.public_key()
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return KEY_ID_PREFIX + hashlib.sha256(raw).hexdigest()[:16]


def make_private_dir(path: str | Path) -> Path:
    """Create ``path`` and its missing parents with mode 0700, whatever the umask (an existing
    directory is left as it is): where private keys and certificates are written.

    :param path: the directory.
    :raises OSError: it cannot be created.
    :return: the directory.
    """
    p = Path(path)
    missing = []
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            os.mkdir(d, 0o700)
        except FileExistsError:
            continue  # made meanwhile by someone else: theirs
        os.chmod(d, 0o700)  # the umask may have masked bits off mkdir's mode, never added them: exact
    return Path(path)


def private_pem(key: PrivateKeyTypes) -> bytes:
    """A private key (Ed25519, or the PKI's ECDSA) as the unencrypted PKCS#8 PEM of its key file."""
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def write_new(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to a file that must not exist yet, with permission bits ``mode`` (``fsync`` ed).

    :raises FileExistsError: the file exists.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def generate_key(name: str, out_dir: str | Path = ".") -> tuple[Path, Path]:
    """Generate an Ed25519 key pair and write ``<name>.key`` (mode 0600) and ``<name>.pub``.

    :param name: the signer's name (see :data:`SIGNER_PATTERN`), also the files' stem.
    :param out_dir: the directory to write into (created if missing).
    :raises ConfigError: invalid name, or either file already exists (nothing is overwritten).
    :return: ``(private_path, public_path)``.
    """
    validate_signer(name)
    out = make_private_dir(out_dir)
    private_path, public_path = out / f"{name}{PRIVATE_SUFFIX}", out / f"{name}{PUBLIC_SUFFIX}"
    for path in (private_path, public_path):
        if path.exists() or path.is_symlink():
            raise ConfigError(f"refusing to overwrite existing key file {path}; choose another name or directory")
    private_key = Ed25519PrivateKey.generate()
    public_pem = private_key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    try:
        write_new(private_path, private_pem(private_key), 0o600)
    except FileExistsError as exc:
        raise ConfigError(f"refusing to overwrite existing key file {private_path}") from exc
    try:
        write_new(public_path, public_pem, 0o644)
    except FileExistsError as exc:
        private_path.unlink()
        raise ConfigError(f"refusing to overwrite existing key file {public_path}") from exc
    logger.info("generated signing key %s (%s) in %s", name, key_id(private_key), out)
    return private_path, public_path


def read_bounded(path: str | Path, limit: int, what: str) -> bytes:
    """Read a key, certificate, config or signature file with the store's one bounded reader.

    :func:`adapters_store.readers.read_input_file`: a regular file only (a symbolic link is
    followed once), opened non-blocking, at most ``limit`` plus one byte read; a FIFO, a
    device such as ``/dev/zero``, a directory or an oversized file is refused before
    anything is read, so the call neither blocks nor reads without bound.

    :param path: the file.
    :param limit: the largest acceptable size in bytes.
    :param what: how to call the file in the error (``"public key file"``).
    :raises ConfigError: the file is missing, unreadable, not a regular file, or too large.
    :return: its bytes.
    """
    from adapters_store.errors import BadInputFile
    from adapters_store.readers import read_input_file

    try:
        return read_input_file(path, limit, what="it")
    except BadInputFile as exc:
        if not os.path.lexists(path):
            raise ConfigError(f"{what} {path} does not exist") from None
        raise ConfigError(f"cannot read {what} {path}: {exc.reason}") from None


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    """Load an Ed25519 private key from a PEM PKCS#8 file written by :func:`generate_key`.

    Logs a warning when the file is readable by group or others.

    :param path: the ``.key`` file.
    :raises ConfigError: missing or unreadable file, not PEM, or not an Ed25519 private key.
    :return: the private key.
    """
    data = read_bounded(path, MAX_KEY_FILE, "private key file")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
        raise ConfigError(f"{path} is not an unencrypted PEM private key: {exc}") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(f"{path} holds a {type(key).__name__}, not an Ed25519 private key")
    if stat.S_IMODE(Path(path).stat().st_mode) & 0o077:
        logger.warning("private key file %s is readable by other users; chmod 600 it", path)
    return key


def load_public_key(path: str | Path) -> Ed25519PublicKey:
    """Load an Ed25519 public key from a PEM file written by :func:`generate_key`.

    :param path: the ``.pub`` file.
    :raises ConfigError: missing or unreadable file, not PEM, or not an Ed25519 public key.
    :return: the public key.
    """
    data = read_bounded(path, MAX_KEY_FILE, "public key file")
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
        raise ConfigError(f"{path} is not a PEM public key: {exc}") from exc
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError(f"{path} holds a {type(key).__name__}, not an Ed25519 public key")
    return key

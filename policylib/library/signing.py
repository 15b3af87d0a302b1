"""Signatures of a policy library, and the DEMO key that signs the shipped one.

The shipped library (``policylib/library/data``) is signed with a DEMO key whose private
half lives in the repository (``data/demo-key/DEMO-policylib-demo.key``): anyone can sign
anything with it, so a signature by it proves nothing about who made an adapter.
``policylib demo`` trusts it (:data:`DEMO_PUBLIC_KEY`) so that the demo runs with a trust
policy on; nothing else trusts it by default. Deployments sign their adapters with their
own keys (``policylib keys generate``, ``policylib sign``) and trust only those.

:func:`sign_library` signs every task of a library's listing into its store (signature
objects linked to each adapter, ``Store.add_signature``); run ``python -m
policylib.library.signing`` to sign the shipped library again after a rebuild.
:func:`~policylib.library.seed.seed_store` copies a library's signatures with its adapters.
:func:`sign_store` signs every task of a store with a deployment's key (``python -m
policylib.library.signing --store DIR --key NAME.key --trust KEYS``: the bootstrap of a
server with ``--trust`` on a store seeded from the DEMO-signed library).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from policylib.errors import ArtifactError, PolicylibError
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import library_signatures

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

__all__ = [
    "DEMO_KEY_DIR",
    "DEMO_PRIVATE_KEY",
    "DEMO_PUBLIC_KEY",
    "DEMO_SIGNER",
    "sign_library",
    "sign_store",
]

logger = logging.getLogger(__name__)

#: The DEMO signer's name: it says what it is wherever a signature by it is shown.
DEMO_SIGNER = "DEMO-policylib-demo"
#: Directory of the DEMO key pair (and a README.txt: DEMO KEY, NEVER TRUST IN PRODUCTION).
DEMO_KEY_DIR = LIBRARY_DIR / "demo-key"
#: The DEMO private key (public: it is in the repository).
DEMO_PRIVATE_KEY = DEMO_KEY_DIR / f"{DEMO_SIGNER}.key"
#: The DEMO public key, trusted by ``policylib demo`` only.
DEMO_PUBLIC_KEY = DEMO_KEY_DIR / f"{DEMO_SIGNER}.pub"


class _PublicDemoKey(logging.Filter):
    """Drops the warning that the DEMO private key is readable by others: it is public by design."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(isinstance(a, str | Path) and Path(a) == DEMO_PRIVATE_KEY for a in record.args or ())


def _load_key(key: Path) -> Ed25519PrivateKey:
    """Load a private key; the DEMO key without the warning that others can read it."""
    from policylib.trust import load_private_key

    keys_logger = logging.getLogger("policylib.trust.keys")
    quiet = _PublicDemoKey()
    keys_logger.addFilter(quiet)
    try:
        return load_private_key(key)
    finally:
        keys_logger.removeFilter(quiet)


def sign_library(
    library: Path = LIBRARY_DIR, key: Path = DEMO_PRIVATE_KEY, signer: str | None = None
) -> dict[str, str]:
    """Sign every task of a library's listing with ``key`` and store the signatures in its store.

    A task whose adapter already carries a signature by this key for that task and base is
    left as it is, so signing again adds nothing.

    :param library: library directory (``library.json`` and ``store/``; default: the shipped one).
    :param key: the private key file (default: the DEMO key).
    :param signer: the signer's name (default: the key file's stem).
    :raises ArtifactError: no listing there.
    :raises ConfigError: the key cannot be loaded.
    :return: ``{task: signature object digest}`` of the signatures added.
    """
    from adapters_store import Store

    listing = read_listing(library)
    base = listing["base"]["digest"]
    tasks = {task: (entry["adapter"], base) for task, entry in listing["tasks"].items()}
    return _sign_tasks(Store(Path(library) / "store"), tasks, key, signer, str(library))


def _sign_tasks(
    store: Any, tasks: dict[str, tuple[str, str]], key: Path, signer: str | None, where: str
) -> dict[str, str]:
    """Sign each ``{task: (adapter digest, base digest)}`` with ``key`` into ``store``, unless signed already."""
    from policylib.trust import key_id, parse_signature, sign_adapter

    private_key = _load_key(key)
    kid, name = key_id(private_key), signer if signer is not None else Path(key).stem
    added: dict[str, str] = {}
    for task, (adapter, base) in sorted(tasks.items()):
        have = [parse_signature(doc).statement for doc in store.signatures(adapter)]
        if any(st.key_id == kid and st.task == task and st.base == base for st in have):
            continue
        added[task] = str(store.add_signature(adapter, sign_adapter(private_key, name, adapter, task, base)))
    logger.info("signed %d of %d tasks of %s with %s (%s)", len(added), len(tasks), where, name, kid)
    return added


def sign_store(store: Path, key: Path, signer: str | None = None, trust: Sequence[Path] = ()) -> dict[str, str]:
    """Sign the adapter every task of a store points at with ``key`` (its ``base_digest``), in that store.

    This brings a store seeded from the shipped (DEMO-signed) library under a deployment's
    own key, so that ``policylib serve --trust`` can select its tasks. Signing again adds nothing.

    :param store: the store directory.
    :param key: the private key file (``NAME.key``).
    :param signer: the signer's name (default: the key file's stem).
    :param trust: the public keys (files or directories of ``*.pub``) the server will trust:
        if given, ``key`` must be one of them (else the signatures would serve nothing).
    :raises ConfigError: the key cannot be loaded, or it is not among ``trust``.
    :raises ArtifactError: a task points at an object that is not an adapter of a base.
    :return: ``{task: signature object digest}`` of the signatures added.
    """
    from adapters_store import Store, formats
    from policylib.errors import ConfigError
    from policylib.trust import TrustSet, key_id

    if trust:
        kid = key_id(_load_key(key))
        trusted = TrustSet.from_paths(trust)
        if kid not in trusted:
            known = ", ".join(trusted.describe()) or "no key"
            raise ConfigError(f"{key} ({kid}) is not among the trusted keys ({known}): its signatures would not serve")
    st = Store(store)
    tasks: dict[str, tuple[str, str]] = {}
    for task, digest in st.refs().items():
        parsed = formats.parse_object(st.get(digest), source=f"{task} ({digest})")
        base = parsed.meta.get("base_digest")
        if parsed.kind != formats.KIND_ADAPTER or not isinstance(base, str):
            raise ArtifactError(f"task {task} of {store} points at {digest}, not an adapter of a base")
        tasks[task] = (str(digest), base)
    return _sign_tasks(st, tasks, key, signer, str(store))


def _check_signed(library: Path) -> None:
    listing = read_listing(library)
    unsigned = [t for t, e in listing["tasks"].items() if not library_signatures(e["adapter"], library)]
    if unsigned:
        raise ArtifactError(f"library {library} has unsigned tasks: {', '.join(unsigned)}")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m policylib.library.signing``: sign the shipped library again with the DEMO key;
    with ``--store DIR --key NAME.key [--trust KEYS]``, sign every task of a store with that key
    (the bootstrap of a server started with ``--trust``, e.g. ``docker/compose.trust.yaml``).
    Exit 0, or 2 after one ``error:`` line."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m policylib.library.signing", description=main.__doc__)
    p.add_argument("--store", type=Path, help="Sign every task of this store (default: the shipped library).")
    p.add_argument("--key", type=Path, help="Private key file (NAME.key); needed with --store.")
    p.add_argument("--signer", help="Signer's name (default: the key file's stem).")
    p.add_argument("--trust", type=Path, action="append", default=[], help="A trusted public key or directory.")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.store is None:
        for task, digest in sign_library().items():
            logger.info("signed %s: %s", task, digest)
        _check_signed(LIBRARY_DIR)
        return 0
    if args.key is None:
        p.error("--store needs --key")
    try:
        added = sign_store(args.store, args.key, args.signer, args.trust)
    except (PolicylibError, OSError) as e:
        sys.stderr.write(f"error: {' '.join(str(e).split())}\n")
        return 2
    logger.info("signed %d task(s) of %s: %s", len(added), args.store, ", ".join(added) or "all were signed already")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Signatures of a policy library, and the DEMO key that signs the shipped one.

The shipped library (``policylib/library/data``) is signed with a DEMO key whose private
half lives in the repository (``data/demo-key/DEMO-policylib-demo.key``): anyone can sign
anything with it, so a signature by it proves nothing about who made an adapter.
``policylib demo`` trusts it (:data:`DEMO_PUBLIC_KEY`) so that the demo runs with a trust
policy on; nothing else trusts it by default. Deployments sign their adapters with their
own keys (``policylib keys generate``, ``policylib sign``) and trust only those.

:func:`sign_library` signs every task of a library's listing into its store (signature
objects linked to each adapter, ``Store.add_signature``), or into a robot's store
(``policylib library sign --key KEY``: the shipped library under a deployment's own key);
run ``python -m policylib.library.signing`` to sign the shipped library again after a rebuild.
:func:`~policylib.library.seed.seed_store` copies a library's signatures with its adapters.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from adapters_store import Store
from policylib.errors import AdapterError, ConfigError
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import library_signatures, seed_store
from policylib.trust import TrustSet, key_id, load_private_key, parse_signature, sign_adapter

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey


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

    keys_logger = logging.getLogger("policylib.trust.keys")
    quiet = _PublicDemoKey()
    keys_logger.addFilter(quiet)
    try:
        return load_private_key(key)
    finally:
        keys_logger.removeFilter(quiet)


def sign_library(
    library: Path = LIBRARY_DIR, key: Path = DEMO_PRIVATE_KEY, signer: str | None = None, store: Store | None = None
) -> dict[str, str]:
    """Sign every task of a library's listing with ``key`` and store the signatures in a store.

    A task whose adapter already carries a signature by this key for that task and base is
    left as it is, so signing again adds nothing. Signing into a robot's store (``store``)
    is how a deployment brings the shipped library under its own key: a store that holds
    no base is seeded from the library first (:func:`~policylib.library.seed.seed_store`),
    and ``serve --trust KEY.pub`` then accepts the library's tasks.

    :param library: library directory (``library.json`` and ``store/``; default: the shipped one).
    :param key: the private key file (default: the DEMO key).
    :param signer: the signer's name (default: the key file's stem).
    :param store: the store to sign into (default: the library's own store).
    :raises AdapterError: no listing there, or ``store`` holds another base or lacks the
        library's adapters.
    :raises ConfigError: the key cannot be loaded.
    :return: ``{task: signature object digest}`` of the signatures added.
    """

    listing = read_listing(library)
    private_key = _load_key(key)
    kid, name = key_id(private_key), signer if signer is not None else Path(key).stem
    base = listing["base"]["digest"]
    if store is None:
        store = Store(Path(library) / "store")
    else:
        seed_store(store, library)
        _check_holds(store, listing, library)
    added: dict[str, str] = {}
    for task, entry in sorted(listing["tasks"].items()):
        adapter = entry["adapter"]
        have = [parse_signature(doc).statement for doc in store.signatures(adapter)]
        if any(st.key_id == kid and st.task == task and st.base == base for st in have):
            continue
        added[task] = str(store.add_signature(adapter, sign_adapter(private_key, name, adapter, task, base)))
    logger.info("signed %d of %d tasks of %s with %s (%s)", len(added), len(listing["tasks"]), library, name, kid)
    return added


def check_trusted(key: Path, trust: Sequence[Path]) -> None:
    """Refuse to sign with a key that the server will not trust: its signatures would serve nothing.

    :param key: the private key file (``NAME.key``).
    :param trust: the public keys (files or directories of ``*.pub``) of the server's ``--trust``.
    :raises ConfigError: the key cannot be loaded, or its public half is not among ``trust``.
    """

    kid, trusted = key_id(_load_key(key)), TrustSet.from_paths(trust)
    if kid not in trusted:
        known = ", ".join(trusted.describe()) or "no key"
        raise ConfigError(f"{key} ({kid}) is not among the trusted keys ({known}): its signatures would not serve")


def _check_holds(store: Store, listing: dict, library: Path) -> None:
    """Refuse a store that lacks the library's base or one of its adapters (it was seeded from another base)."""
    missing = [t for t, e in sorted(listing["tasks"].items()) if not store.has(e["adapter"])]
    if not store.has(listing["base"]["digest"]) or missing:
        lacks = "base" if not store.has(listing["base"]["digest"]) else f"adapters for {', '.join(missing)}"
        raise AdapterError(
            f"store {store.root} lacks library {library}'s {lacks}: sign into a store seeded from the "
            "library (a store that holds no base yet is seeded first)"
        )


def _check_signed(library: Path) -> None:
    listing = read_listing(library)
    unsigned = [t for t, e in listing["tasks"].items() if not library_signatures(e["adapter"], library)]
    if unsigned:
        raise AdapterError(f"library {library} has unsigned tasks: {', '.join(unsigned)}")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for task, digest in sign_library().items():
        logger.info("signed %s: %s", task, digest)
    _check_signed(LIBRARY_DIR)

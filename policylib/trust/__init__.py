"""Adapter provenance: Ed25519 signing keys, signed statements and the trust policy.

An adapter's digest proves that its bytes did not change; a signature proves who vouched
for them. The signer signs a canonical *statement* naming the adapter digest, its task, its
base digest, the signer's name, the key id and the time (:mod:`policylib.trust.statement`);
the server keeps a :class:`~policylib.trust.trustset.TrustSet` of public keys and refuses
any adapter without a valid signature by one of them.

- :mod:`policylib.trust.keys`: generate, load and identify Ed25519 keys (PEM files).
- :mod:`policylib.trust.statement`: the canonical statement, signing and strict parsing.
- :mod:`policylib.trust.trustset`: the set of trusted public keys and verification.

This room imports only the standard library, ``cryptography``, the bottom rooms of
policylib and the store's one bounded file reader (:mod:`adapters_store.readers`, standard
library only: :func:`policylib.trust.keys.read_bounded`), so every layer above may use it.
"""

# ruff: noqa: F401  (every name imported here is re-exported: __all__ is computed from them below)
import types

from policylib.trust.keys import generate_key, key_id, load_private_key, load_public_key
from policylib.trust.statement import SignedStatement, Statement, parse_signature, sign_adapter
from policylib.trust.trustset import TrustSet

#: Every public name imported above (the submodules are reached as attributes, not re-exported).
__all__ = sorted(n for n, v in globals().items() if not n.startswith("_") and not isinstance(v, types.ModuleType))

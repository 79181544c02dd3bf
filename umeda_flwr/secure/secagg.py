"""Secure aggregation (SecAgg / SecAgg+, Bonawitz et al. 2017, Bell et al. 2020), as parties.

The server learns the sum of the clients' integer vectors modulo ``2^bits`` and nothing
else about any one of them, as long as fewer than ``threshold`` parties collude and at
least ``threshold`` clients survive to the unmasking. This module is the protocol's state
and arithmetic, with no transport: :class:`SecAggClient` and :class:`SecAggServer` exchange
plain Python values stage by stage, so the protocol is tested without Flower's messaging and
a Flower stage (one message round each) only moves these values between nodes.

The stages, as in Flower's ``SecAggPlusWorkflow`` / ``secaggplus_mod``:

1. **advertise keys**: each client makes two EC key pairs (``flwr.supercore.primitives.
   asymmetric``): ``c`` to encrypt the shares it sends, ``s`` to agree on pairwise masks;
   the server relays the public keys to each client's neighbours.
2. **share keys**: each client draws a self-mask seed ``b`` (32 bytes from the OS's
   CSPRNG), splits ``b`` and its ``s`` private key into Shamir shares
   (``flwr.common.secure_aggregation.crypto.shamir``, threshold ``t``) and sends one of each
   to each neighbour, encrypted with the key agreed from the ``c`` pairs (Fernet, through
   ``symmetric_encryption``). The server only relays ciphertexts.
3. **collect masked vectors**: a client sends ``y = x + PRG(b) + sum_j sign(i, j)
   PRG(s_ij) mod 2^bits`` over its neighbours ``j`` still in the round, where ``s_ij`` is
   the ECDH agreement of ``s`` keys (``sign`` is ``+1`` if ``i < j``, else ``-1``), so the
   pairwise masks cancel in the sum of both.
4. **unmask**: every survivor reveals, for each neighbour, its share of ``b`` if that
   neighbour sent a masked vector and its share of the ``s`` key if it did not. The server
   rebuilds ``b`` of every survivor (subtracting ``PRG(b)``) and the ``s`` key of every
   client that dropped after sharing (subtracting the pairwise masks it shared with the
   survivors), and is left with the survivors' plain sum.

A client reveals at most one of the two shares of any neighbour, so the server never gets
both a survivor's ``b`` and its pairwise keys. **PRG** is ChaCha20's keystream
(``cryptography``), keyed by HKDF-SHA256 of the seed with the round's context, read as
little-endian 64-bit words and reduced modulo ``2^bits`` (a power of two: exactly uniform).
Flower's own ``pseudo_rand_gen`` seeds NumPy's Mersenne Twister with 32 bits, which is
not a cryptographic generator, and is not used.

**Neighbourhoods** (SecAgg+): each client masks with ``k`` neighbours on a ring over a
random order of the clients (a Harary graph, :func:`neighbourhoods`) instead of all the
others; ``k = n - 1`` is the original SecAgg. The threshold counts shares among a client's
neighbours and itself.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms
from cryptography.hazmat.primitives.kdf.hkdf import HKDF
from flwr.common.secure_aggregation.crypto.shamir import combine_shares, create_shares
from flwr.common.secure_aggregation.crypto.symmetric_encryption import (
    decrypt,
    encrypt,
    generate_shared_key,
)
from flwr.common.secure_aggregation.secaggplus_utils import (
    share_keys_plaintext_concat,
    share_keys_plaintext_separate,
)
from flwr.supercore.primitives.asymmetric import (
    bytes_to_private_key,
    bytes_to_public_key,
    generate_key_pairs,
    private_key_to_bytes,
    public_key_to_bytes,
)

SEED_BYTES = 32


class SecAggError(RuntimeError):
    """The round cannot be completed (too few survivors or shares, a tampered message)."""


@dataclass(frozen=True)
class SecAggParams:
    """One secure round's parameters, the same at every party.

    ``clients``: the IDs of the clients that start the round; ``threshold``: shares needed
    to rebuild a secret (and survivors needed to unmask); ``bits``: the ring is
    ``Z_(2^bits)``; ``neighbours``: how many others each client masks with (``None``: all);
    ``context``: bytes that make this round's masks differ from any other's (run, round).
    """

    clients: tuple[int, ...]
    threshold: int
    bits: int
    neighbours: int | None = None
    context: bytes = b""

    def __post_init__(self) -> None:
        n = len(self.clients)
        if len(set(self.clients)) != n or n < 2:
            raise ValueError(f"clients must be >= 2 distinct IDs, got {self.clients}")
        if not 1 <= self.bits <= 62:
            raise ValueError(f"bits must be in [1, 62], got {self.bits}")
        k = self.degree
        if not 2 <= self.threshold <= k + 1:
            raise ValueError(
                f"threshold must be in [2, neighbours + 1 = {k + 1}], got {self.threshold}"
            )

    @property
    def degree(self) -> int:
        """Neighbours of each client (``n - 1`` without SecAgg+'s sparse graph)."""
        n = len(self.clients)
        return n - 1 if self.neighbours is None else min(self.neighbours, n - 1)

    @property
    def modulus(self) -> int:
        """The ring's size, ``2^bits``."""
        return 1 << self.bits


def neighbourhoods(clients: Sequence[int], degree: int, order_seed: bytes) -> dict[int, set[int]]:
    """Each client's ``degree`` neighbours: a ring over a random order (a Harary graph).

    Client at position ``p`` of the order neighbours positions ``p +- 1 .. p +- degree / 2``
    (and ``p + floor(n / 2)`` for an odd ``degree``; with an odd ``n`` too some clients then
    get one neighbour more, since every edge goes both ways). The order is a
    permutation drawn from ``order_seed`` through :func:`prg_words`, so every party derives
    the same graph.
    """
    n = len(clients)
    degree = min(degree, n - 1)
    keys = prg_words(order_seed, b"order", n)
    order = [c for _, c in sorted(zip(keys.tolist(), sorted(clients), strict=True))]
    out: dict[int, set[int]] = {c: set() for c in clients}
    for p, c in enumerate(order):
        for d in range(1, degree // 2 + 1):
            for q in (p + d, p - d):
                out[c].add(order[q % n])
        if degree % 2 == 1:
            out[c].add(order[(p + n // 2) % n])
    for c in clients:  # masks cancel only in pairs: make every edge go both ways
        out[c].discard(c)
        for j in out[c]:
            out[j].add(c)
    return out


def prg_words(seed: bytes, purpose: bytes, count: int) -> np.ndarray:
    """``count`` uniform 64-bit words from ChaCha20 keyed by HKDF(``seed``, ``purpose``)."""
    key = HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=b"umeda-secagg/" + purpose)
    cipher = Cipher(algorithms.ChaCha20(key.derive(seed), b"\0" * 16), mode=None)
    stream = cipher.encryptor().update(b"\0" * (8 * count))
    return np.frombuffer(stream, dtype="<u8").astype(np.uint64)


def mask(seed: bytes, purpose: bytes, length: int, bits: int) -> np.ndarray:
    """A uniform vector of ``Z_(2^bits)^length`` from ``seed`` (:func:`prg_words`)."""
    return prg_words(seed, purpose, length) & np.uint64((1 << bits) - 1)


@dataclass
class SecAggClient:
    """One client's side of a secure round (the module docstring's stages 1 to 4)."""

    client_id: int
    params: SecAggParams
    _c_key: object = field(init=False, repr=False)
    _s_key: object = field(init=False, repr=False)
    _seed: bytes = field(init=False, repr=False)
    _public: dict[int, tuple[bytes, bytes]] = field(default_factory=dict, repr=False)
    _held: dict[int, tuple[bytes, bytes]] = field(default_factory=dict, repr=False)
    _neighbours: set[int] = field(default_factory=set, repr=False)

    def __post_init__(self) -> None:
        if self.client_id not in self.params.clients:
            raise ValueError(f"client {self.client_id} is not in the round")
        self._c_key, _ = generate_key_pairs()
        self._s_key, _ = generate_key_pairs()
        self._seed = secrets.token_bytes(SEED_BYTES)

    def advertise_keys(self) -> tuple[bytes, bytes]:
        """Stage 1: this client's public ``c`` and ``s`` keys."""
        return (
            public_key_to_bytes(self._c_key.public_key()),
            public_key_to_bytes(self._s_key.public_key()),
        )

    def share_keys(self, public_keys: Mapping[int, tuple[bytes, bytes]]) -> dict[int, bytes]:
        """Stage 2: ``public_keys`` of its neighbours -> a ciphertext for each of them."""
        self._public = dict(public_keys)
        self._neighbours = set(public_keys) - {self.client_id}
        members = sorted({*self._neighbours, self.client_id})
        if len(members) < self.params.threshold:
            raise SecAggError(
                f"client {self.client_id}: {len(members)} parties, threshold "
                f"{self.params.threshold}"
            )
        sk = private_key_to_bytes(self._s_key)
        seed_shares = create_shares(self._seed, self.params.threshold, len(members))
        key_shares = create_shares(sk, self.params.threshold, len(members))
        out = {}
        for member, b_share, sk_share in zip(members, seed_shares, key_shares, strict=True):
            if member == self.client_id:
                self._held[member] = (b_share, sk_share)
                continue
            plain = share_keys_plaintext_concat(self.client_id, member, b_share, sk_share)
            out[member] = encrypt(self._channel(member), plain)
        return out

    def masked_input(self, vector: np.ndarray, ciphertexts: Mapping[int, bytes]) -> np.ndarray:
        """Stage 3: keep the neighbours' shares (``ciphertexts`` by sender), send ``y``.

        ``vector`` holds integers in ``[0, 2^bits)``; the reply is masked by this client's
        own seed and by a pairwise mask with every neighbour that sent it a share.

        Raises
        ------
        SecAggError
            If a ciphertext does not decrypt, or names another sender or recipient.

        """
        x = np.asarray(vector)
        if x.ndim != 1 or x.dtype.kind not in "iu":
            raise ValueError(f"the vector must be 1-D integers, got {x.dtype} {x.shape}")
        if len(x) and (int(x.min()) < 0 or int(x.max()) >= self.params.modulus):
            raise ValueError(f"the vector's entries must be in [0, 2^{self.params.bits})")
        for sender, ciphertext in ciphertexts.items():
            try:
                src, dst, b_share, sk_share = share_keys_plaintext_separate(
                    decrypt(self._channel(sender), ciphertext)
                )
            except Exception as err:  # noqa: BLE001 - any failure is a tampered message
                raise SecAggError(f"client {self.client_id}: bad share from {sender}") from err
            if (src, dst) != (sender, self.client_id):
                raise SecAggError(f"client {self.client_id}: share of {src} to {dst} relayed")
            self._held[sender] = (b_share, sk_share)
        live = set(ciphertexts) & self._neighbours
        bits, n = self.params.bits, len(x)
        y = x.astype(np.uint64) + mask(self._seed, self._purpose(b"self"), n, bits)
        for j in sorted(live):
            pair = mask(self._pair_seed(j), self._purpose(b"pair"), n, bits)
            y = y + pair if self.client_id < j else y - pair
        return y & np.uint64(self.params.modulus - 1)

    def unmask(self, survivors: Sequence[int], dropped: Sequence[int]) -> dict[int, bytes]:
        """Stage 4: the share of ``b`` of each surviving and of ``sk`` of each dropped neighbour.

        Raises
        ------
        SecAggError
            If the server asks for both shares of one client, or for an unknown one.

        """
        both = set(survivors) & set(dropped)
        if both:
            raise SecAggError(f"client {self.client_id}: asked for both shares of {both}")
        out = {}
        for j in survivors:
            if j in self._held:
                out[j] = self._held[j][0]
        for j in dropped:
            if j in self._held and j != self.client_id:
                out[j] = self._held[j][1]
        return out

    def _channel(self, peer: int) -> bytes:
        return generate_shared_key(self._c_key, bytes_to_public_key(self._public[peer][0]))

    def _pair_seed(self, peer: int) -> bytes:
        return pair_seed(self._s_key, self._public[peer][1])

    def _purpose(self, kind: bytes) -> bytes:
        return kind + b"/" + self.params.context


def pair_seed(private_key: object, peer_public: bytes) -> bytes:
    """The pairwise mask seed two clients agree on (ECDH of their ``s`` keys, HKDF'd)."""
    return generate_shared_key(private_key, bytes_to_public_key(peer_public))


@dataclass
class SecAggServer:
    """The server's side: relays keys and shares, sums the masked vectors, unmasks the sum."""

    params: SecAggParams
    graph: dict[int, set[int]] = field(default_factory=dict)
    public: dict[int, tuple[bytes, bytes]] = field(default_factory=dict)
    shared: set[int] = field(default_factory=set)
    masked: dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        order_seed = b"umeda-secagg-order/" + self.params.context
        self.graph = neighbourhoods(self.params.clients, self.params.degree, order_seed)

    def relay_keys(self, advertised: Mapping[int, tuple[bytes, bytes]]) -> dict[int, dict]:
        """Stage 1 -> 2: each client gets its neighbours' (and its own) public keys."""
        self.public = dict(advertised)
        return {
            i: {j: advertised[j] for j in {*self.graph[i], i} if j in advertised}
            for i in advertised
        }

    def relay_shares(self, ciphertexts: Mapping[int, Mapping[int, bytes]]) -> dict[int, dict]:
        """Stage 2 -> 3: each client gets the ciphertexts addressed to it."""
        self.shared = set(ciphertexts)
        inbox: dict[int, dict[int, bytes]] = {i: {} for i in self.shared}
        for sender, out in ciphertexts.items():
            for dst, ciphertext in out.items():
                if dst in inbox and dst in self.graph[sender]:
                    inbox[dst][sender] = ciphertext
        return inbox

    def collect(self, masked: Mapping[int, np.ndarray]) -> tuple[list[int], list[int]]:
        """Stage 3 -> 4: the survivors and the clients that dropped after sharing keys."""
        self.masked = {i: np.asarray(y, dtype=np.uint64) for i, y in masked.items()}
        survivors = sorted(set(self.masked) & self.shared)
        if len(survivors) < self.params.threshold:
            raise SecAggError(
                f"{len(survivors)} masked vectors, fewer than the threshold "
                f"{self.params.threshold}: the sum cannot be unmasked"
            )
        return survivors, sorted(self.shared - set(survivors))

    def unmask(self, revealed: Mapping[int, Mapping[int, bytes]], length: int) -> np.ndarray:
        """Stage 4: the survivors' plain sum modulo ``2^bits`` from their revealed shares."""
        survivors = sorted(self.masked)
        bits, top = self.params.bits, np.uint64(self.params.modulus - 1)
        total = np.zeros(length, dtype=np.uint64)
        for y in self.masked.values():
            total = total + y
        context = self.params.context
        for j in survivors:
            seed = self._rebuild(j, 0, revealed)
            total = total - mask(seed, b"self/" + context, length, bits)
        for j in sorted(self.shared - set(survivors)):
            sk = bytes_to_private_key(self._rebuild(j, 1, revealed))
            for k in sorted(self.graph[j] & set(survivors)):
                pair = mask(pair_seed(sk, self.public[k][1]), b"pair/" + context, length, bits)
                # Survivor k added sign(k, j) PRG(s_kj); take it back out.
                total = total - pair if k < j else total + pair
        return total & top

    def _rebuild(self, client: int, which: int, revealed: Mapping[int, Mapping[int, bytes]]):
        shares = [r[client] for r in revealed.values() if client in r]
        if len(shares) < self.params.threshold:
            raise SecAggError(
                f"{len(shares)} shares of client {client}'s "
                f"{'seed' if which == 0 else 'key'}, fewer than the threshold "
                f"{self.params.threshold}"
            )
        try:
            return combine_shares(shares[: self.params.threshold])
        except ValueError as err:
            raise SecAggError(f"client {client}'s shares do not combine") from err


def default_threshold(degree: int) -> int:
    """A threshold that survives a third of a client's neighbourhood dropping: ``ceil(2/3 (k+1))``.

    The unmasking needs that many of a client's neighbours (and itself); a collusion of
    fewer learns nothing of its seed or key.
    """
    return max(2, math.ceil(2 * (degree + 1) / 3))


__all__ = [
    "SecAggClient",
    "SecAggError",
    "SecAggParams",
    "SecAggServer",
    "default_threshold",
    "mask",
    "neighbourhoods",
    "prg_words",
]

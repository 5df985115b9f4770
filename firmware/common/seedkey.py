"""SecurityAccess (0x27) seed and key: XTEA over the seed under a per-ECU 128-bit secret.

Integers only (32-bit words), so the ECU computes it in its tick and the flash tool
(``hil/tester/flash.py``) with the same
function. Why XTEA: a real block cipher (Needham and Wheeler,
1997) in a dozen lines of 32-bit adds, shifts and xors, the kind of algorithm ECUs use for
seed/key, where a linear or xor-only mapping would give the secret away from one seed/key pair.

The secret is not a constant of the firmware: :func:`secret_words` derives it from the
project's key file (``keys/dev.key``, the one the images are signed with) and the target name,
at boot, so each ECU of a project has its own, and only a holder of the key file can unlock.
"""
# fxp: tick

from __future__ import annotations

import hashlib
import hmac

from canlayer.intwidth import U32

MASK32 = 0xFFFF_FFFF
XTEA_DELTA = 0x9E37_79B9
XTEA_ROUNDS = 32
SEED_MIX = 0xA5A5_A5A5  # the second half of the block: the seed's complement-like twin


def secret_words(key: bytes, target: str) -> tuple[U32, U32, U32, U32]:
    """The 128-bit seed/key secret of ``target`` under the project key (boot code, not tick).
    Four U32 words: in this tick module a plain ``int`` is an I32 to the width checker."""
    digest = hmac.new(key, b"hil-bench seedkey " + target.encode(), hashlib.sha256).digest()
    return tuple(int.from_bytes(digest[i:i + 4], "big") for i in range(0, 16, 4))  # type: ignore[return-value]


def key_for_seed(seed: U32, secret: tuple[U32, U32, U32, U32]) -> U32:
    """The key the ECU expects for ``seed``: the first word of XTEA(secret, seed, seed ^ mix)."""
    v0: U32 = seed & MASK32
    v1: U32 = (seed ^ SEED_MIX) & MASK32
    s: U32 = 0
    for _ in range(XTEA_ROUNDS):
        v0 = (v0 + ((((v1 << 4) ^ (v1 >> 5)) + v1) ^ (s + secret[s & 3]))) & MASK32
        s = (s + XTEA_DELTA) & MASK32
        v1 = (v1 + ((((v0 << 4) ^ (v0 >> 5)) + v0) ^ (s + secret[(s >> 11) & 3]))) & MASK32
    return v0


def next_seed(state: U32) -> U32:
    """xorshift32 (Marsaglia 2003): the ECU's seed generator; never 0 from a non-zero state
    (a zero seed means "already unlocked")."""
    x: U32 = state & MASK32
    x ^= (x << 13) & MASK32
    x ^= x >> 17
    x ^= (x << 5) & MASK32
    return x

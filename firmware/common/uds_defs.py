"""What the ECU's UDS server and the bench's flash and diagnostic tools agree on (ISO 14229-1).

One place for the numbers both sides use: the server (``firmware/common/uds.py``) and the
tools (``hil/tester/flash.py``) import them from here; the CAN
ids are in the DBCs (messages with the
``DiagRole`` attribute), not here. Timings are in milliseconds, the server counts them in 1 ms
ticks. Sources: REFERENCE section 8 (the sequence, the negative response codes, P2 50 ms,
P2* 5000 ms, S3 about 5 s), ISO 14229-1 for the service and sub-function numbers.
"""

from __future__ import annotations

# --------------------------------------------------------------------------- sessions (0x10)
SESSION_DEFAULT = 0x01
SESSION_PROGRAMMING = 0x02
SESSION_EXTENDED = 0x03
SESSION_NAMES = {SESSION_DEFAULT: "default", SESSION_PROGRAMMING: "programming",
                 SESSION_EXTENDED: "extended"}

# --------------------------------------------------------------------------- timing
P2_MS = 50  # the server answers (or says 0x78 pending) within this
P2_STAR_MS = 5000  # after a 0x78, the final answer (or the next 0x78) within this
S3_MS = 5000  # a non-default session without a request for this long drops to default
PENDING_EVERY_MS = 2000  # a long job repeats 0x78 this often (well inside P2*)
ERASE_MS = 400  # an erase of a bank takes this long (flash sectors), answered with 0x78

# --------------------------------------------------------------------------- security (0x27)
SECURITY_LEVEL = 0x01  # requestSeed 0x01, sendKey 0x02: the programming level
SECURITY_ATTEMPTS = 3  # wrong keys before the lockout
SECURITY_LOCKOUT_MS = 10_000  # after the last allowed wrong key, requestSeed gets 0x37

# --------------------------------------------------------------------------- routines (0x31)
RID_ERASE = 0xFF00  # erase the inactive bank (the download goes there)
RID_CHECK_MEMORY = 0x0202  # CRC-32 of the downloaded bytes against the tester's (4 bytes)
RID_CHECK_DEPENDENCIES = 0xFF01  # the whole image verified (header, CRC, tag, target,
#                                  version); only then is the bank bootable
ROUTINE_OK = 0x00
ROUTINE_FAILED = 0x01

# --------------------------------------------------------------------------- download (0x34..)
MEMORY_ADDRESS = 0x0000_0000  # the calibration area: the only address a download may name
ADDRESS_AND_LENGTH_FORMAT = 0x44  # 4-byte address, 4-byte size
MAX_BLOCK_LENGTH = 258  # maxNumberOfBlockLength: SID + counter + 256 data bytes
BLOCK_DATA_BYTES = MAX_BLOCK_LENGTH - 2
LENGTH_FORMAT = 0x20  # the 0x74 reply's lengthFormatIdentifier: MNBL in 2 bytes

# --------------------------------------------------------------------------- identifiers (0x22)
DID_SOFTWARE_VERSION = 0xF189  # ASCII "X.Y.Z" of the active image ("0.0.0": defaults)
DID_IMAGE_CRC = 0xFD01  # U32: the active image's payload CRC-32 (``hil image show``'s)
DID_ACTIVE_BANK = 0xFD02  # U8: 0 none (defaults or the command line), 1 bank a, 2 bank b
DID_BOOT_COUNT = 0xFD03  # U32: boots of this NVM (every start and every reset)
DID_BOOT_SOURCE = 0xFD04  # ASCII: what booted, and why a bank was passed over
DID_PROGRAMMING_ERROR = 0xFD05  # U8 NRC + ASCII reason of the last refused download
DID_ECU_STATE = 0xFD06  # U8: the application's state (INIT 0, RUN 1, LIMP 2)
DID_FREEZE_FRAME = 0xFD10  # in a 0x19 04 snapshot: U32 ms of the first occurrence, I32 value
DID_LIVE_BASE = 0xF200  # F200 + i: the i-th of ``BusSpec.live_signals(node)``, I32 raw value
BANK_CODES = {None: 0, "a": 1, "b": 2}

# --------------------------------------------------------------------------- DTCs (0x19, 0x14)
DTC_HIGH = 0x10  # DTC number = 0x10BB00 for DTC bit BB: P1000 + bit in SAE J2012 notation
DTC_STATUS_TEST_FAILED = 0x01
DTC_STATUS_CONFIRMED = 0x08
DTC_STATUS_AVAILABILITY = DTC_STATUS_TEST_FAILED | DTC_STATUS_CONFIRMED
DTC_SNAPSHOT_RECORD = 0x01  # the one freeze record: first tick (U32 ms) and value (I32)
DTC_GROUP_ALL = 0xFFFFFF


def dtc_number(bit: int) -> int:
    """The 3-byte DTC of DTC bit ``bit``."""
    return (DTC_HIGH << 16) | (bit << 8)


def dtc_bit(number: int) -> int | None:
    """The DTC bit of a 3-byte DTC number (None if it is not one of ours)."""
    if number >> 16 != DTC_HIGH or number & 0xFF or (number >> 8) & 0xFF > 15:
        return None
    return (number >> 8) & 0xFF

"""Object dictionary of the winch drive: indices, subindices, COB-ID bases, NMT, EMCY and SDO abort codes.

The numbers are CiA 301 / CiA 402 (can-protocol.md, sections 1.1-1.3 and 1.8) plus the manufacturer
area of this drive (0x2000 and up): the test hooks of the emulator and the load-cell tension.
``protocol/winch_drive.eds`` declares the same objects; ``tests/test_pdo_eds.py`` checks that every
index named here exists there.

Units of the drive objects: positions in encoder counts ("position units", see :mod:`protocol.units`),
velocities in counts/s, accelerations in counts/s^2, times in ms unless named otherwise, the
load-cell tension in units of ``load_cell.resolution_N`` newtons.
"""

from __future__ import annotations

# --- COB-ID bases of the predefined connection set (CiA 301) --------------------------------------
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY = 0x080  # + node id
COB_TIME = 0x100
COB_TPDO1 = 0x180  # + node id
COB_RPDO1 = 0x200  # + node id
COB_SDO_TX = 0x580  # server -> client, + node id
COB_SDO_RX = 0x600  # client -> server, + node id
COB_HEARTBEAT = 0x700  # + node id

COB_ID_INVALID = 1 << 31  # bit 31 of a PDO COB-ID: PDO not valid
COB_ID_NO_RTR = 1 << 30
COB_ID_MASK = 0x7FF  # 11-bit identifiers only

# --- NMT (CiA 301) -----------------------------------------------------------------------------
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_COMMANDS = (NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION)

# Heartbeat / boot-up payload byte: the NMT state.
NMT_STATE_BOOTUP = 0x00
NMT_STATE_STOPPED = 0x04
NMT_STATE_OPERATIONAL = 0x05
NMT_STATE_PRE_OPERATIONAL = 0x7F
NMT_STATE_NAMES = {
    NMT_STATE_BOOTUP: "INITIALISING",
    NMT_STATE_STOPPED: "STOPPED",
    NMT_STATE_OPERATIONAL: "OPERATIONAL",
    NMT_STATE_PRE_OPERATIONAL: "PRE-OPERATIONAL",
}

# --- Communication profile area (CiA 301) ---------------------------------------------------------
DEVICE_TYPE = 0x1000  # U32; 0x00020192 = CiA 402 servo drive
ERROR_REGISTER = 0x1001  # U8
PREDEFINED_ERROR_FIELD = 0x1003  # array: sub0 number of errors (write 0 clears), sub1 newest
PREDEFINED_ERROR_FIELD_LENGTH = 8
COB_ID_SYNC = 0x1005
COMMUNICATION_CYCLE_PERIOD = 0x1006  # U32, us
SYNC_WINDOW_LENGTH = 0x1007  # U32, us
COB_ID_EMCY = 0x1014
CONSUMER_HEARTBEAT_TIME = 0x1016  # array, sub n: (node_id << 16) | time_ms
PRODUCER_HEARTBEAT_TIME = 0x1017  # U16, ms
IDENTITY = 0x1018
SYNC_COUNTER_OVERFLOW = 0x1019
ERROR_BEHAVIOUR = 0x1029  # sub1 communication error: 0 pre-op, 1 no change, 2 stopped
RPDO1_COMMUNICATION = 0x1400
RPDO1_MAPPING = 0x1600
TPDO1_COMMUNICATION = 0x1800
TPDO1_MAPPING = 0x1A00
# Subindices of the PDO communication records.
PDO_COB_ID = 1
PDO_TRANSMISSION_TYPE = 2
PDO_INHIBIT_TIME = 3  # 100 us units
PDO_EVENT_TIMER = 5  # ms; on an RPDO: the deadline monitor (EMCY 0x8250)
PDO_SYNC_START = 6

DEVICE_TYPE_VALUE = 0x00020192

# --- Device profile area (CiA 402) ----------------------------------------------------------------
ABORT_CONNECTION_OPTION = 0x6007  # I16: 0 none, 1 fault, 2 disable voltage, 3 quick stop
ERROR_CODE = 0x603F  # U16, the code of the last EMCY
CONTROLWORD = 0x6040  # U16
STATUSWORD = 0x6041  # U16
QUICK_STOP_OPTION = 0x605A  # I16
SHUTDOWN_OPTION = 0x605B  # I16
DISABLE_OPERATION_OPTION = 0x605C  # I16
HALT_OPTION = 0x605D  # I16
FAULT_REACTION_OPTION = 0x605E  # I16: 0 brake at once (coast, the holding brake closes), 1/2 ramp
MODES_OF_OPERATION = 0x6060  # I8
MODES_OF_OPERATION_DISPLAY = 0x6061  # I8
POSITION_DEMAND_VALUE = 0x6062  # I32
POSITION_ACTUAL_VALUE = 0x6064  # I32
FOLLOWING_ERROR_WINDOW = 0x6065  # U32 counts; 0 or 0xFFFFFFFF = monitoring off
FOLLOWING_ERROR_TIMEOUT = 0x6066  # U16 ms
POSITION_WINDOW = 0x6067  # U32 counts, for statusword bit 10 (target reached)
VELOCITY_ACTUAL_VALUE = 0x606C  # I32 counts/s
TARGET_POSITION = 0x607A  # I32
SOFTWARE_POSITION_LIMIT = 0x607D  # array: sub1 min, sub2 max (I32 counts)
MAX_MOTOR_SPEED = 0x6080  # U32, counts/s (this drive states it in position units, not rpm)
PROFILE_DECELERATION = 0x6084  # U32 counts/s^2 (halt ramp)
QUICK_STOP_DECELERATION = 0x6085  # U32 counts/s^2
INTERPOLATION_TIME_PERIOD = 0x60C2  # record: sub1 U8 value, sub2 I8 exponent of 10 s
MAX_ACCELERATION = 0x60C5  # U32 counts/s^2
FOLLOWING_ERROR_ACTUAL = 0x60F4  # I32 counts = demand - actual
SUPPORTED_DRIVE_MODES = 0x6502  # U32; bit 7 = CSP

FOLLOWING_ERROR_WINDOW_OFF = 0xFFFFFFFF
SUPPORTED_DRIVE_MODES_VALUE = 0x80  # CSP only

# --- Manufacturer area: test hooks of the emulated drive and the load cell --------------------------
TEST_HOOKS = 0x2000  # record of fault-injection hooks, all rw over SDO
HOOK_TPDO_DROP_PER_MILLE = 1  # U16 0..1000: share of TPDOs not sent (seeded)
HOOK_TPDO_DELAY_CYCLES = 2  # U8 0..MAX_TPDO_DELAY_CYCLES: TPDOs sent this many SYNCs late
HOOK_HEARTBEAT_STOP = 3  # U8 0/1: the heartbeat producer falls silent
HOOK_RAISE_FAULT = 4  # U16: writing a non-zero code raises that drive fault (EMCY + FAULT)
HOOK_FREEZE_ENCODER = 5  # U8 0/1: 0x6064 keeps its last value while the motor moves
HOOK_BREAK_CABLE = 6  # U8: writing 1 breaks this winch's cable (irreversible); reads 1 when broken
HOOK_SEED = 7  # U32: seed of the TPDO-drop generator (re-seeds on write)
TEST_HOOKS_SUBS = 7
MAX_TPDO_DELAY_CYCLES = 16

DIAGNOSTICS = 0x2010  # record of counters (U32, ro)
DIAG_RPDO_RECEIVED = 1
DIAG_PDO_LENGTH_ERRORS = 2  # RPDOs of the wrong length (EMCY 0x8210)
DIAG_REFERENCE_LIMIT = 3  # targets outside 0x607D, ignored (EMCY 0x8612)
DIAG_TPDO_SENT = 4
DIAG_TPDO_DROPPED = 5  # by the drop hook
DIAG_SYNC_RECEIVED = 6
DIAG_FRAMES_IGNORED = 7  # frames the adapter consumed nothing from (unknown COB-ID, RTR, bad SDO length, ...)
DIAGNOSTICS_SUBS = 7

LOAD_CELL_TENSION = 0x2100  # U16, units of load_cell.resolution_N, saturating at 0xFFFF; TPDO1

# --- EMCY error codes (CiA 301 / CiA 402; can-protocol.md 1.8) ------------------------------------
EMCY_NO_ERROR = 0x0000
EMCY_GENERIC = 0x1000
EMCY_OVERCURRENT = 0x2310
EMCY_I2T = 0x2350
EMCY_DC_LINK_OVERVOLTAGE = 0x3210
EMCY_BRAKE_CHOPPER = 0x7110
EMCY_MOTOR_BLOCKED = 0x7121
EMCY_ENCODER = 0x7305
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat consumer timeout
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_SYNC_LENGTH = 0x8240  # unexpected SYNC data length
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REFERENCE_LIMIT = 0x8612
EMCY_SYNC_LOSS = 0x8700  # sync controller: SYNC missing for longer than 1.5 x 0x1006
EMCY_ROPE_BROKEN = 0xFF01  # device specific: the load cell lost its cable

# Error register 0x1001 bits.
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10
ERR_REG_PROFILE = 0x20
ERR_REG_MANUFACTURER = 0x80


def error_register_bits(code: int) -> int:
    """The 0x1001 bit (besides bit 0, generic) that an EMCY error code sets (CiA 301 table)."""
    top = code & 0xF000
    if top == 0x2000:
        return ERR_REG_CURRENT
    if top == 0x3000:
        return ERR_REG_VOLTAGE
    if top == 0x4000:
        return ERR_REG_TEMPERATURE
    if code & 0xFF00 in (0x8100, 0x8200):
        return ERR_REG_COMMUNICATION
    if code & 0xFF00 in (0x8600, 0x8700):
        return ERR_REG_PROFILE
    if code & 0xFF00 == 0xFF00:
        return ERR_REG_MANUFACTURER
    return 0


# --- SDO abort codes (CiA 301) ------------------------------------------------------------------------
ABORT_NOT_IN_OD = 0x06020000
ABORT_SUBINDEX = 0x06090011
ABORT_READ_ONLY = 0x06010002
ABORT_WRITE_ONLY = 0x06010001
ABORT_LENGTH = 0x06070010
ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_CANNOT_MAP = 0x06040041
ABORT_MAP_LENGTH = 0x06040042
ABORT_DEVICE_STATE = 0x08000022
ABORT_RESOURCE = 0x060A0023
ABORT_GENERAL = 0x08000000

# --- Modes of operation ---------------------------------------------------------------------------
MODE_NONE = 0
MODE_PP = 1
MODE_PV = 3
MODE_HOMING = 6
MODE_IP = 7
MODE_CSP = 8
MODE_CSV = 9
MODE_CST = 10

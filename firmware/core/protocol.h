/* Message types, codes and body sizes of protocol v1 (docs/protocol.md). */
#ifndef MOTORID_PROTOCOL_H
#define MOTORID_PROTOCOL_H

#define PROTOCOL_VERSION 1u

enum {
    MSG_HELLO = 0x01,
    MSG_INFO = 0x02,
    MSG_RUN = 0x03,
    MSG_STOP = 0x04,
    MSG_HEARTBEAT = 0x05,
    MSG_ACK = 0x06,
    MSG_NACK = 0x07,
    MSG_SAMPLES = 0x10,
    MSG_DONE = 0x11,
    MSG_FAULT = 0x12
};

enum { /* body bytes of host messages (type byte excluded) */
    BODY_HELLO = 1,
    BODY_RUN = 29,
    BODY_STOP = 0,
    BODY_HEARTBEAT = 0
};

enum {
    NACK_BAD_CRC = 1,
    NACK_UNKNOWN_TYPE = 2,
    NACK_BAD_LENGTH = 3,
    NACK_BAD_PARAMETER = 4,
    NACK_BUSY = 5
};

enum {
    FAULT_NONE = 0,
    FAULT_HOST_TIMEOUT = 1,
    FAULT_LIMIT = 2,
    FAULT_OVERRUN = 3,
    FAULT_BAD_COMMAND = 4,
    FAULT_WATCHDOG_RESET = 5
};

enum { EXCITATION_STEP = 1, EXCITATION_PRBS = 2 };

enum { DONE_COMPLETE = 0, DONE_STOPPED = 1, DONE_FAULT = 2 };

enum { STATE_IDLE = 0, STATE_RUNNING = 1, STATE_FAULT = 2 };

#define MAX_BLOCK 32u              /* samples per SAMPLES message */
#define HOST_TIMEOUT_DEFAULT_MS 500u

#endif

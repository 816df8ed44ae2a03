/* Message types, codes and body sizes of protocol v2 (docs/protocol.md). The firmware speaks
 * v2 only: its frames carry the v2 CRC (initial value 0xFFFF, core/crc16.h). */
#ifndef MOTORID_PROTOCOL_H
#define MOTORID_PROTOCOL_H

#include "crc16.h"

#define PROTOCOL_VERSION 2u
#define PROTOCOL_CRC_INIT CRC16_INIT_V2

/* The version INFO announces. A test build may announce another one (make
 * ANNOUNCE_VERSION=N) to show that the host refuses it; the framing stays v2. */
#ifndef ANNOUNCE_VERSION
#define ANNOUNCE_VERSION PROTOCOL_VERSION
#endif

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
    MSG_FAULT = 0x12,
    MSG_SETPOINTS = 0x14,
    MSG_CONTROL = 0x15
};

enum { /* body bytes of host messages (type byte excluded) */
    BODY_HELLO = 1,
    BODY_RUN = 37,
    BODY_STOP = 0,
    BODY_HEARTBEAT = 0,
    BODY_CONTROL = 10,
    BODY_SETPOINTS_HEADER = 7 /* then n x i16 */
};

enum { /* body bytes of device messages */
    BODY_INFO = 35,
    BODY_DEVICE_HEARTBEAT = 9,
    BODY_DONE = 21,
    BODY_FAULT = 5,
    SAMPLES_HEADER = 17 /* type byte included */
};

enum {
    NACK_BAD_CRC = 1,
    NACK_UNKNOWN_TYPE = 2,
    NACK_BAD_LENGTH = 3,
    NACK_BAD_PARAMETER = 4,
    NACK_BUSY = 5,
    NACK_VERSION_MISMATCH = 6,
    NACK_NOT_RUNNING = 7,
    NACK_BUFFER_FULL = 8,
    NACK_NO_CONTROLLER = 9
};

enum {
    FAULT_NONE = 0,
    FAULT_HOST_TIMEOUT = 1,
    FAULT_LIMIT = 2,
    FAULT_OVERRUN = 3,
    FAULT_BAD_COMMAND = 4,
    FAULT_WATCHDOG_RESET = 5,
    FAULT_RUNAWAY = 6
};

enum {
    EXCITATION_STEP = 1,
    EXCITATION_PRBS = 2,
    EXCITATION_SQUARE = 3,
    EXCITATION_RAMP = 4,
    EXCITATION_STREAM = 5
};

enum { MODE_OPEN_LOOP = 0, MODE_CLOSED_LOOP = 1 };

enum { CHANNEL_CURRENT = 0x01, CHANNEL_SETPOINT = 0x02 };

enum {
    CAPABILITY_CURRENT = 0x01,
    CAPABILITY_STREAM = 0x02,
    CAPABILITY_CLOSED_LOOP = 0x04,
    CAPABILITY_CONTINUOUS = 0x08
};

enum { CURRENT_SENSE_NONE = 0, CURRENT_SENSE_BIDIRECTIONAL = 1, CURRENT_SENSE_MAGNITUDE = 2 };

enum { DONE_COMPLETE = 0, DONE_STOPPED = 1, DONE_FAULT = 2 };

enum { STATE_IDLE = 0, STATE_RUNNING = 1, STATE_FAULT = 2 };

#define MAX_PAYLOAD 250u           /* bytes of a frame's payload, type byte included */
#define MAX_BLOCK 32u              /* samples per SAMPLES message (INFO.max_block) */
#define SETPOINTS_MAX 100u         /* values per SETPOINTS message */
#define HOST_TIMEOUT_DEFAULT_MS 500u
#define SPEED_SHIFT 4u             /* setpoints and speed errors in 1/16 count per period */


/* ---- bodies as they are on the wire -----------------------------------------------------
 * core/ keeps these message bodies in memory in their wire layout (packed, little-endian), so
 * that a body is read or sent as bytes. That needs a little-endian CPU (the AVR, x86, ARM
 * Cortex-M are) and packed structs (GNU C). */
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "core/ keeps message bodies in their little-endian wire layout: little-endian CPUs only"
#endif
#if !defined(__GNUC__)
#error "core/ needs packed structs (GNU C's __attribute__((packed)))"
#endif
#define WIRE __attribute__((packed))
#define WIRE_SIZE(type, bytes) typedef char wire_size_##type[sizeof(type) == (bytes) ? 1 : -1]

#include <stdint.h>

/* RUN bytes 17 .. 34: what the device generates (core/excitation.h). */
typedef struct WIRE {
    uint8_t kind;           /* EXCITATION_* */
    uint32_t repeat;        /* restart every repeat samples counted from delay; 0: never */
    uint16_t delay;         /* samples at 0 before the excitation starts */
    int16_t low;            /* PRBS low, SQUARE low, RAMP start */
    int16_t high;           /* STEP level, PRBS high, SQUARE high, RAMP end */
    uint8_t order;          /* PRBS LFSR length 2..16 */
    uint16_t taps;          /* PRBS Galois mask */
    uint16_t seed;          /* PRBS initial state != 0 */
    uint16_t clock_period;  /* PRBS samples per LFSR step; SQUARE half period; RAMP length */
} excitation_params_t;
WIRE_SIZE(excitation_params_t, 18);

typedef struct WIRE {
    uint16_t experiment_id;
    uint32_t sample_period_us;
    uint32_t n_samples;     /* 0: continuous, until STOP */
    uint8_t block_size;
    uint16_t limit_duty;
    uint16_t host_timeout_ms;
    uint8_t mode;           /* MODE_* */
    uint8_t channels;       /* CHANNEL_* */
    excitation_params_t excitation;
    int16_t underrun_duty;
} run_body_t;
WIRE_SIZE(run_body_t, BODY_RUN);

typedef struct WIRE {
    uint16_t experiment_id;
    uint32_t n_samples;
    uint32_t n_blocks;
    uint16_t overruns;
    uint16_t tx_dropped;
    uint16_t rx_overflows;
    uint16_t quadrature_errors;
    uint16_t underruns;
    uint8_t reason;         /* DONE_* */
} done_body_t;
WIRE_SIZE(done_body_t, BODY_DONE);

typedef struct WIRE {
    uint16_t experiment_id;
    uint16_t seq;
    uint32_t t0_us;
    uint32_t k0;
    uint8_t n;
    uint8_t channels;
    uint16_t underruns;     /* the experiment's underruns at the end of this block */
} samples_header_t;
WIRE_SIZE(samples_header_t, SAMPLES_HEADER - 1);

typedef struct WIRE {
    int16_t kp, ki;
    uint8_t shift;
    uint8_t flags;
    uint16_t runaway_samples;
    uint16_t runaway_margin;
} control_body_t;
WIRE_SIZE(control_body_t, BODY_CONTROL);

#endif

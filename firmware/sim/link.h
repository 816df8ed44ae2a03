/* The serial link of uno-sim: UART0 of the simulated Uno bridged to a pseudo-terminal, with
 * the line's timing, the ATmega328P's receiver, and faults a test asks for.
 *
 * Host -> device: the bytes the host writes to the pty arrive at the UART one per character
 * time (10 bits at the firmware's baud rate, from UBRR0 and U2X0), as on a wire. The
 * receiver holds what the ATmega's does: two characters in the receive buffer and one in the
 * shift register; a character that completes while those three are unread is lost and DOR0
 * is set for the firmware to see (simavr's own UART would buffer 64).
 *
 * Device -> host: every byte the UART sends goes to the pty as soon as it is sent.
 *
 * Faults (seeded, reproducible for one byte sequence):
 *   - each byte, in the directions asked, is dropped, duplicated or corrupted (one to eight
 *     bits flipped) with probability `rate`, the kinds asked in turn at random;
 *   - on the device's frames: the SAMPLES message with sequence number `drop_seq` of every
 *     experiment is lost whole; from the SAMPLES message that holds sample `stall_at` on
 *     (those with k0 + n > stall_at) every SAMPLES message is lost, and so is the DONE of
 *     that experiment, while all others pass (the device runs on and answers, but its
 *     stream has stopped and never ends).
 * Every fault is logged ("fault ..." lines) and counted ("faults ..." at exit).
 */
#ifndef MOTORID_SIM_LINK_H
#define MOTORID_SIM_LINK_H

#include <stdint.h>
#include <stdio.h>

#include <sim_avr.h>

enum { LINK_DROP = 1, LINK_DUPLICATE = 2, LINK_CORRUPT = 4 };
enum { LINK_RX = 1, LINK_TX = 2 }; /* RX: host -> device; TX: device -> host */

typedef struct {
    double rate;          /* probability per byte, 0: no byte faults */
    unsigned kinds;       /* LINK_DROP | LINK_DUPLICATE | LINK_CORRUPT */
    unsigned directions;  /* LINK_RX | LINK_TX */
    uint64_t seed;
    double from_s, until_s; /* byte faults from from_s to until_s of simulated time (0: on) */
    long drop_seq;        /* -1: none */
    long long stall_at;   /* -1: none */
} link_faults_t;

/* Open the pty and connect it to UART0 of avr. Returns 0, or -1 (errno set). */
int link_init(avr_t *avr, const link_faults_t *faults, FILE *log, int trace);

/* The pty's slave path, for the host. */
const char *link_pty_name(void);

/* Move bytes between the pty and the UART: call often from the simulation thread (every
 * few microseconds of simulated time). */
void link_poll(void);

/* Counters for the closing statistics. */
void link_report(FILE *log);

/* Simulated cycle of the last byte the UART received. */
avr_cycle_count_t link_last_rx_cycle(void);
unsigned long link_rx_bytes(void);
unsigned long link_tx_bytes(void);

#endif

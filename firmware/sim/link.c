#define _GNU_SOURCE
#include "link.h"

#include <errno.h>
#include <fcntl.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

#include <avr_uart.h>
#include <sim_io.h>
#include <sim_regbit.h>

#define RX_QUEUE 65536u  /* host bytes not yet on the line */
#define TX_QUEUE 1048576u /* device bytes not yet taken by the pty */
#define FRAME_MAX 600u
/* The ATmega328P holds three unread characters: two in the receive buffer, one in the shift
 * register. simavr hands a character to the firmware one character time after it entered its
 * FIFO, so its FIFO holds one more than the chip would at that instant. */
#define RECEIVER_HOLDS (3 + 1)
#define UBRR0L_ADDR 0xC4
#define UBRR0H_ADDR 0xC5
#define UCSR0A_ADDR 0xC0
#define U2X0_BIT (1u << 1)

typedef struct {
    uint8_t *data;
    size_t size, head, tail; /* head: next write; tail: next read */
} queue_t;

static size_t queue_used(const queue_t *q) { return q->head - q->tail; }

static int queue_push(queue_t *q, uint8_t byte)
{
    if (queue_used(q) == q->size) {
        return -1;
    }
    q->data[q->head++ % q->size] = byte;
    return 0;
}

static int queue_pop(queue_t *q)
{
    if (q->head == q->tail) {
        return -1;
    }
    return q->data[q->tail++ % q->size];
}

typedef struct {
    unsigned long drop, duplicate, corrupt;
} fault_counts_t;

static struct {
    avr_t *avr;
    avr_uart_t *uart;
    avr_irq_t *uart_input;
    int master, slave;
    char slave_name[128];
    FILE *log;
    int trace;
    link_faults_t faults;
    uint64_t rng;

    queue_t rx, tx;
    avr_cycle_count_t next_rx_cycle; /* when the character on the line completes */
    int rx_pending;                  /* a duplicated byte comes again next: -1 none */
    avr_cycle_count_t last_rx_cycle;
    unsigned long rx_bytes, tx_bytes, rx_lost, tx_overflow;

    uint8_t frame[FRAME_MAX]; /* the device frame being sent, until its delimiter */
    size_t frame_len;
    unsigned long frames, blocks_dropped, blocks_stalled;
    int stalling; /* this experiment's stream has stalled */
    fault_counts_t counts[2]; /* [0] rx, [1] tx */
} L;

static unsigned long long now_us(void)
{
    return (unsigned long long)(L.avr->cycle / (L.avr->frequency / 1000000u));
}

/* xorshift64*: uniform in [0, 1) */
static uint64_t next_random(void)
{
    L.rng ^= L.rng >> 12;
    L.rng ^= L.rng << 25;
    L.rng ^= L.rng >> 27;
    return L.rng * 2685821657736338717ULL;
}

static double uniform(void) { return (double)(next_random() >> 11) * (1.0 / 9007199254740992.0); }

/* The fault for one byte in direction dir (LINK_RX or LINK_TX): 0 none, else a kind. */
static unsigned byte_fault(unsigned dir)
{
    const link_faults_t *f = &L.faults;
    if (f->rate <= 0 || !(f->directions & dir)
        || (double)L.avr->cycle < f->from_s * (double)L.avr->frequency
        || (f->until_s > 0 && (double)L.avr->cycle >= f->until_s * (double)L.avr->frequency)
        || uniform() >= f->rate) {
        return 0;
    }
    unsigned kinds[3], n = 0;
    for (unsigned k = LINK_DROP; k <= LINK_CORRUPT; k <<= 1) {
        if (f->kinds & k) {
            kinds[n++] = k;
        }
    }
    return n ? kinds[next_random() % n] : 0;
}

/* byte through the fault injection of direction dir; calls out() 0, 1 or 2 times */
static void with_faults(unsigned dir, uint8_t byte, void (*out)(uint8_t))
{
    unsigned kind = byte_fault(dir);
    fault_counts_t *c = &L.counts[dir == LINK_RX ? 0 : 1];
    const char *where = dir == LINK_RX ? "rx" : "tx";
    switch (kind) {
    case LINK_DROP:
        c->drop++;
        fprintf(L.log, "fault %llu %s drop %02x\n", now_us(), where, byte);
        return;
    case LINK_DUPLICATE:
        c->duplicate++;
        fprintf(L.log, "fault %llu %s duplicate %02x\n", now_us(), where, byte);
        out(byte);
        out(byte);
        return;
    case LINK_CORRUPT: {
        uint8_t flipped = (uint8_t)(byte ^ (uint8_t)(1u + next_random() % 255u));
        c->corrupt++;
        fprintf(L.log, "fault %llu %s corrupt %02x %02x\n", now_us(), where, byte, flipped);
        out(flipped);
        return;
    }
    default:
        out(byte);
    }
}

/* ---- device -> host ------------------------------------------------------------------- */

static void to_pty(uint8_t byte)
{
    if (queue_push(&L.tx, byte) != 0) {
        L.tx_overflow++; /* the host has not read for a megabyte: the bridge drops */
    }
}

/* The first `want` payload bytes of a COBS frame (without its delimiter); their number. */
static size_t cobs_prefix(const uint8_t *in, size_t n, uint8_t *out, size_t want)
{
    size_t i = 0, o = 0;
    while (i < n && o < want) {
        uint8_t code = in[i++];
        if (code == 0) {
            break;
        }
        for (uint8_t j = 1; j < code && i < n && o < want; j++) {
            out[o++] = in[i++];
        }
        if (code != 0xFF && o < want && i < n) {
            out[o++] = 0;
        }
    }
    return o;
}

/* A whole device frame (delimiter included): lost to a frame fault, or on through the byte
 * faults. */
static void frame_done(void)
{
    uint8_t p[16];
    size_t got = cobs_prefix(L.frame, L.frame_len - 1, p, sizeof p);
    L.frames++;
    if (got >= 15 && p[0] == 0x10) { /* SAMPLES: type, id, seq, t0, k0, n */
        unsigned seq = (unsigned)(p[3] | (p[4] << 8));
        unsigned long long k0 = (unsigned long long)p[9] | ((unsigned long long)p[10] << 8)
                                | ((unsigned long long)p[11] << 16) | ((unsigned long long)p[12] << 24);
        unsigned n = p[13];
        if (L.faults.drop_seq >= 0 && seq == (unsigned)L.faults.drop_seq) {
            L.blocks_dropped++;
            fprintf(L.log, "lost %llu block seq %u k0 %llu n %u\n", now_us(), seq, k0, n);
            return;
        }
        if (L.faults.stall_at >= 0 && k0 + n > (unsigned long long)L.faults.stall_at) {
            L.blocks_stalled++;
            L.stalling = 1;
            fprintf(L.log, "stalled %llu block seq %u k0 %llu n %u\n", now_us(), seq, k0, n);
            return;
        }
    } else if (got >= 1 && p[0] == 0x11 && L.stalling) {
        /* a stalled stream never ends: its DONE stays away too */
        fprintf(L.log, "stalled %llu done\n", now_us());
        return;
    } else if (got >= 1 && p[0] == 0x05 && L.stalling) {
        /* and the device falls silent: an idle HEARTBEAT would tell the host that the
         * experiment ended and only its tail was lost on the link (a counted gap) */
        return;
    } else if (got >= 2 && p[0] == 0x06 && p[1] == 0x03) {
        L.stalling = 0; /* ACK(RUN): a new experiment streams until its own stall */
    }
    for (size_t i = 0; i < L.frame_len; i++) {
        with_faults(LINK_TX, L.frame[i], to_pty);
    }
}

static void on_uart_output(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t byte = (uint8_t)value;
    L.tx_bytes++;
    if (L.faults.drop_seq < 0 && L.faults.stall_at < 0) {
        with_faults(LINK_TX, byte, to_pty); /* no frame faults: no need to hold frames */
        return;
    }
    if (L.frame_len < FRAME_MAX) {
        L.frame[L.frame_len++] = byte;
    }
    if (byte == 0) {
        frame_done();
        L.frame_len = 0;
    }
}

/* ---- host -> device ------------------------------------------------------------------- */

static avr_cycle_count_t character_cycles(void)
{
    unsigned ubrr = (unsigned)(L.avr->data[UBRR0L_ADDR] | ((L.avr->data[UBRR0H_ADDR] & 0x0F) << 8));
    unsigned per_bit = (L.avr->data[UCSR0A_ADDR] & U2X0_BIT) ? 8u : 16u;
    return (avr_cycle_count_t)(ubrr + 1u) * per_bit * 10u; /* 8N1: 10 bits */
}

/* One character completes at the receiver. */
static void to_uart(uint8_t byte)
{
    if (!avr_regbit_get(L.avr, L.uart->rxen)) {
        return; /* the receiver is off: the byte goes nowhere, as on a board */
    }
    const uart_fifo_t *in = &L.uart->input; /* characters received, not yet read */
    unsigned unread = (unsigned)((in->write + uart_fifo_fifo_size - in->read) & (uart_fifo_fifo_size - 1));
    if (unread >= RECEIVER_HOLDS) {
        L.rx_lost++;
        avr_regbit_setto(L.avr, L.uart->dor, 1);
        fprintf(L.log, "overrun %llu %02x\n", now_us(), byte);
        return;
    }
    if (L.trace) {
        fprintf(L.log, "rx %llu %02x\n", now_us(), byte);
    }
    L.last_rx_cycle = L.avr->cycle;
    L.rx_bytes++;
    avr_raise_irq(L.uart_input, byte);
}

void link_poll(void)
{
    /* the host's bytes into the queue */
    uint8_t buf[4096];
    size_t room = L.rx.size - queue_used(&L.rx);
    if (room > 0) {
        ssize_t n = read(L.master, buf, room < sizeof buf ? room : sizeof buf);
        for (ssize_t i = 0; i < n; i++) {
            queue_push(&L.rx, buf[i]);
        }
    }
    /* simavr 1.6 times a character as 11 bits (a parity bit always): 8N1 has 10 */
    avr_cycle_count_t t = character_cycles();
    if (L.uart->cycles_per_byte != t && avr_regbit_get(L.avr, L.uart->rxen)) {
        L.uart->cycles_per_byte = t;
    }
    /* one character at a time onto the line, at the line's rate */
    avr_cycle_count_t now = L.avr->cycle;
    if (now >= L.next_rx_cycle) {
        int byte = L.rx_pending; /* the second of a duplicated byte */
        L.rx_pending = -1;
        unsigned kind = 0;
        if (byte < 0) {
            byte = queue_pop(&L.rx);
            kind = byte >= 0 ? byte_fault(LINK_RX) : 0;
        }
        if (byte >= 0) {
            /* back to back while the host keeps the line busy, else from now */
            L.next_rx_cycle = (L.next_rx_cycle + t > now) ? L.next_rx_cycle + t : now + t;
            fault_counts_t *c = &L.counts[0];
            if (kind == LINK_DROP) { /* its character time passes with nothing received */
                c->drop++;
                fprintf(L.log, "fault %llu rx drop %02x\n", now_us(), byte);
            } else {
                if (kind == LINK_DUPLICATE) {
                    c->duplicate++;
                    fprintf(L.log, "fault %llu rx duplicate %02x\n", now_us(), byte);
                    L.rx_pending = byte;
                } else if (kind == LINK_CORRUPT) {
                    uint8_t flipped = (uint8_t)(byte ^ (uint8_t)(1u + next_random() % 255u));
                    c->corrupt++;
                    fprintf(L.log, "fault %llu rx corrupt %02x %02x\n", now_us(), byte, flipped);
                    byte = flipped;
                }
                to_uart((uint8_t)byte);
            }
        }
    }
    /* the device's bytes to the host */
    while (queue_used(&L.tx) > 0) {
        size_t n = 0;
        size_t used = queue_used(&L.tx);
        while (n < sizeof buf && n < used) {
            buf[n] = L.tx.data[(L.tx.tail + n) % L.tx.size];
            n++;
        }
        ssize_t w = write(L.master, buf, n);
        if (w <= 0) {
            break; /* the pty is full (nobody reads) or closed: later */
        }
        L.tx.tail += (size_t)w;
    }
}

/* ---- setup and statistics ------------------------------------------------------------- */

static avr_uart_t *find_uart0(avr_t *avr)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && strcmp(io->kind, "uart") == 0 && ((avr_uart_t *)io)->name == '0') {
            return (avr_uart_t *)io;
        }
    }
    return NULL;
}

int link_init(avr_t *avr, const link_faults_t *faults, FILE *log, int trace)
{
    memset(&L, 0, sizeof L);
    L.avr = avr;
    L.log = log;
    L.trace = trace;
    L.faults = *faults;
    L.rng = faults->seed * 0x9E3779B97F4A7C15ULL + 0x2545F4914F6CDD1DULL;
    if (L.rng == 0) {
        L.rng = 1;
    }
    L.rx_pending = -1;
    L.uart = find_uart0(avr);
    if (!L.uart) {
        errno = ENODEV;
        return -1;
    }
    L.rx.size = RX_QUEUE;
    L.tx.size = TX_QUEUE;
    L.rx.data = malloc(RX_QUEUE);
    L.tx.data = malloc(TX_QUEUE);
    if (!L.rx.data || !L.tx.data) {
        return -1;
    }
    L.master = posix_openpt(O_RDWR | O_NOCTTY);
    if (L.master < 0 || grantpt(L.master) != 0 || unlockpt(L.master) != 0) {
        return -1;
    }
    const char *name = ptsname(L.master);
    if (!name) {
        return -1;
    }
    snprintf(L.slave_name, sizeof L.slave_name, "%s", name);
    /* hold the slave open ourselves, raw: the master never hangs up between hosts */
    L.slave = open(L.slave_name, O_RDWR | O_NOCTTY);
    if (L.slave < 0) {
        return -1;
    }
    struct termios tio;
    if (tcgetattr(L.slave, &tio) == 0) {
        cfmakeraw(&tio);
        tcsetattr(L.slave, TCSANOW, &tio);
    }
    fcntl(L.master, F_SETFL, fcntl(L.master, F_GETFL) | O_NONBLOCK);
    L.uart_input = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart_output, NULL);
    return 0;
}

const char *link_pty_name(void) { return L.slave_name; }
avr_cycle_count_t link_last_rx_cycle(void) { return L.last_rx_cycle; }
unsigned long link_rx_bytes(void) { return L.rx_bytes; }
unsigned long link_tx_bytes(void) { return L.tx_bytes; }

void link_report(FILE *log)
{
    const fault_counts_t *r = &L.counts[0], *t = &L.counts[1];
    fprintf(log, "faults rx %lu %lu %lu tx %lu %lu %lu\n", r->drop, r->duplicate, r->corrupt,
            t->drop, t->duplicate, t->corrupt);
    fprintf(log, "frames %lu lost %lu stalled %lu\n", L.frames, L.blocks_dropped,
            L.blocks_stalled);
    fprintf(log, "receiver_overruns %lu\n", L.rx_lost);
    fprintf(log, "pty_dropped %lu\n", L.tx_overflow);
}

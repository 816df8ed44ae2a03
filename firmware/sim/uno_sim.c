/* uno-sim: the real motorid firmware ELF on a simulated Arduino Uno, driving a simulated
 * DC motor with a quadrature encoder, UART0 bridged to a pseudo-terminal.
 *
 *   uno-sim --elf build/motorid-uno.elf --pty-file /tmp/x/pty --log /tmp/x/log \
 *           --J 2e-5 --b 1e-5 --R 2 --L 2e-3 --K1 0.05 --K2 0.05 --supply 12 --cpr 1200
 *
 * The pty path is printed on stdout ("pty /dev/pts/N") and written to --pty-file once the
 * firmware has switched its UART receiver on; hand it to the host (`motorid run --port ...`). Physics: the bridge
 * output is supply x direction x (PWM pin high) cycle by cycle, averaged over each sub-step
 * (--step-us, default 4 us), and the motor of motorid.motor is advanced with its exact
 * zero-order hold over that sub-step; the encoder pins follow floor(theta * cpr / 2 pi).
 * Simulated time is paced to the wall clock.
 *
 * The log (--log) gets one line per change of the applied duty, measured over windows of
 * 16384 cycles (1.024 ms):
 *   duty <sim_us> <wall_monotonic_ns> <sim_us_of_last_received_byte> <duty_of_256>
 * with --trace also "tick <sim_us> <encoder_count>" at every Timer1 interrupt entry and
 * "rx <sim_us> <byte>" for every byte handed to the UART, and on exit (SIGTERM, SIGINT or
 * --duration):
 *   isr sample <count> <min_cycles> <max_cycles> <mean_cycles>  (Timer1 compare A, entry to reti)
 *   isr encoder <count> <min_cycles> <max_cycles> <mean_cycles> (INT0 and INT1)
 *   isr uart <count> <min_cycles> <max_cycles> <mean_cycles>    (USART RX and UDRE)
 *   cpu <busy_fraction>
 *   time <sim_s> <wall_s> <lag_dropped_s>
 *   uart <rx_bytes> <tx_bytes>
 *   encoder <counts>
 *   quadrature <jumps> <firmware_errors>   (jumps made by --encoder-jump; the firmware's count)
 *   rx_overflows <firmware_count>          (received bytes the firmware's receive ring dropped)
 *   watchdog <WDTCSR>                                          (the watchdog as left armed)
 * The firmware's counts are read from its RAM, at the addresses its ELF gives the variables
 * quadrature_errors and rx_overflows (avr/hal_avr.c); -1 where the ELF has no such symbol.
 *
 * --encoder-jump <s> moves the encoder pins two states at once at simulated time s (both
 * change in the same cycle), once, as a glitch on both lines would: an illegal quadrature
 * transition. The firmware counts it and leaves its count as it was, so its count stays the
 * shaft's while the pins run two states ahead of the shaft (at rest both pins are then low:
 * after a watchdog reset simavr would slow down, see drive_encoder()).
 */
#define _GNU_SOURCE
#include <getopt.h>
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_timer.h>
#include <avr_uart.h>
#include <parts/uart_pty.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_interrupts.h>

#include "motor_plant.h"

#define FREQUENCY 16000000u
#define TIMER1_COMPA_VECTOR 11 /* ATmega328P */
#define INT0_VECTOR 1
#define INT1_VECTOR 2
#define USART_RX_VECTOR 18
#define USART_UDRE_VECTOR 19
#define DUTY_WINDOW_CYCLES 16384u
#define UCSR0B_ADDR 0xC1 /* data-space address */
#define RXEN0_BIT (1u << 4)
#define WDTCSR_ADDR 0x60
#define PORTD_ADDR 0x2B
#define PWM_PORT_BIT (1u << 6) /* PD6 */
#define TCCR0A_ADDR 0x44
#define COM0A1_BIT (1u << 7)

typedef struct {
    avr_cycle_count_t start, min, max, total, count;
} isr_stats_t;

typedef struct {
    avr_t *avr;
    uart_pty_t uart;
    motor_plant_t plant;
    double supply;
    double counts_per_rad;
    avr_cycle_count_t step_cycles;
    FILE *log;
    int trace;

    /* bridge inputs */
    int pwm_level, oc0a_level, dir1, dir2;
    avr_cycle_count_t pwm_since, high_cycles;

    /* encoder outputs */
    avr_irq_t *enc_a, *enc_b;
    long long encoder_count;  /* the shaft's count */
    long long encoder_offset; /* pins minus shaft: 2 per --encoder-jump made */
    avr_cycle_count_t jump_cycle; /* 0: no jump */
    unsigned jumps;

    /* firmware counters, data-space addresses (0: not in the ELF) */
    uint16_t fw_quadrature_errors, fw_rx_overflows;

    /* applied-duty log */
    double window_signed_high;
    avr_cycle_count_t window_cycles;
    long last_duty;
    int logged_any;

    /* host -> device bytes */
    avr_irq_t *uart_xon;
    unsigned steps;
    const char *pty_file;
    int announced; /* the pty path was published: the firmware's receiver is on */

    /* measurements */
    isr_stats_t isr_sample, isr_encoder, isr_uart;
    avr_cycle_count_t sleep_cycles, last_rx_cycle, last_step_cycle;
    unsigned long rx_bytes, tx_bytes;
    long long wall_start_ns;  /* wall time of cycle 0, moved on by dropped lag */
    long long wall_origin_ns; /* wall time at start */
    long long lag_dropped_ns;
} sim_t;

static sim_t sim;
static volatile sig_atomic_t stop_requested;

static long long monotonic_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static unsigned long long cycles_to_us(avr_cycle_count_t c)
{
    return (unsigned long long)(c / (FREQUENCY / 1000000u));
}

/* Keep simulated time on the wall clock. When the simulation falls behind (the machine is
 * busy), the lag is dropped rather than caught up: a burst faster than real time would
 * squeeze device time against the host's wall-clock heartbeats. */
static void pace(void)
{
    long long target = sim.wall_start_ns + (long long)(sim.avr->cycle * (1e9 / FREQUENCY));
    long long now = monotonic_ns();
    if (target > now + 1000000LL) {
        struct timespec ts = {target / 1000000000LL, target % 1000000000LL};
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
    } else if (now - target > 2000000LL) {
        sim.lag_dropped_ns += now - target;
        sim.wall_start_ns += now - target;
    }
}

static void on_sleep(avr_t *avr, avr_cycle_count_t how_long)
{
    (void)avr;
    sim.sleep_cycles += how_long + 1; /* simavr adds one cycle to every sleep */
    pace();
}

/* The level on D6 as the chip drives it: Timer0's compare output while it owns the pin
 * (COM0A1 set), else PORTD6. simavr 1.6 drives the pin from PORTD on every write to PORTD,
 * also while the compare output owns it, so the firmware's direction writes at each tick
 * would cut a PWM pulse short (by up to 1 % of the duty over a 1 ms window). */
static void update_pwm_level(void)
{
    int level = (sim.avr->data[TCCR0A_ADDR] & COM0A1_BIT) ? sim.oc0a_level
                                                          : (sim.avr->data[PORTD_ADDR] & PWM_PORT_BIT) != 0;
    if (level == sim.pwm_level) {
        return;
    }
    avr_cycle_count_t now = sim.avr->cycle;
    if (sim.pwm_level) {
        sim.high_cycles += now - sim.pwm_since;
    }
    sim.pwm_since = now;
    sim.pwm_level = level;
}

static void on_pwm_pin(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    update_pwm_level();
}

static void on_oc0a(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    sim.oc0a_level = value != 0;
    update_pwm_level();
}

static void on_dir1(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    sim.dir1 = value != 0;
}

static void on_dir2(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    sim.dir2 = value != 0;
}

static void on_isr(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    isr_stats_t *st = param;
    if (value) {
        st->start = sim.avr->cycle;
        if (sim.trace && st == &sim.isr_sample) {
            fprintf(sim.log, "tick %llu %lld\n", cycles_to_us(sim.avr->cycle), sim.encoder_count);
        }
        return;
    }
    avr_cycle_count_t d = sim.avr->cycle - st->start;
    if (st->count == 0 || d < st->min) {
        st->min = d;
    }
    if (d > st->max) {
        st->max = d;
    }
    st->total += d;
    st->count++;
}

static void print_isr(const char *name, const isr_stats_t *st)
{
    fprintf(sim.log, "isr %s %llu %llu %llu %.1f\n", name, (unsigned long long)st->count,
            (unsigned long long)st->min, (unsigned long long)st->max,
            st->count ? (double)st->total / (double)st->count : 0.0);
}

static void on_uart_rx(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (sim.trace) {
        fprintf(sim.log, "rx %llu %02x\n", cycles_to_us(sim.avr->cycle), value);
    }
    sim.last_rx_cycle = sim.avr->cycle;
    sim.rx_bytes++;
}

static void on_uart_tx(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    sim.tx_bytes++;
}

/* Quadrature phase of a count: A leads B for positive rotation. Count 0 has both pins high:
 * simavr 1.6 starts polling a low INT pin every cycle while EICRA still holds its reset
 * value (low-level mode) and never stops while the pin stays low, which would slow the
 * simulation to half speed with the shaft at rest. */
static void drive_encoder(long long count)
{
    static const int a_of_phase[4] = {1, 0, 0, 1};
    static const int b_of_phase[4] = {1, 1, 0, 0};
    int phase = (int)(count & 3);
    /* simavr 1.6 re-drives a pulled-up input pin to 1 on every PORTD write unless the pin's
     * "external" level is set: keep that level equal to the encoder's output */
    avr_ioport_external_t ext = {.name = 'D', .mask = (1u << 2) | (1u << 3),
                                 .value = (unsigned)((a_of_phase[phase] << 2)
                                                     | (b_of_phase[phase] << 3))};
    avr_ioctl(sim.avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
    avr_raise_irq(sim.enc_a, (uint32_t)a_of_phase[phase]);
    avr_raise_irq(sim.enc_b, (uint32_t)b_of_phase[phase]);
}

static void log_duty(avr_cycle_count_t now)
{
    long duty = lround(sim.window_signed_high * 256.0 / (double)sim.window_cycles);
    if (!sim.logged_any || duty != sim.last_duty) {
        fprintf(sim.log, "duty %llu %lld %llu %ld\n", cycles_to_us(now), monotonic_ns(),
                cycles_to_us(sim.last_rx_cycle), duty);
        sim.last_duty = duty;
        sim.logged_any = 1;
    }
    sim.window_signed_high = 0;
    sim.window_cycles = 0;
}

/* Publish the pty once the firmware has switched its UART receiver on: a host that writes
 * before that would lose its bytes (as on a real board). */
static void announce_pty(void)
{
    sim.announced = 1;
    printf("pty %s\n", sim.uart.pty.slavename);
    fflush(stdout);
    if (!sim.pty_file) {
        return;
    }
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.tmp", sim.pty_file);
    FILE *f = fopen(tmp, "w");
    if (!f || fprintf(f, "%s\n", sim.uart.pty.slavename) < 0 || fclose(f) != 0
        || rename(tmp, sim.pty_file) != 0) {
        perror(sim.pty_file);
        _exit(2);
    }
}

static avr_cycle_count_t on_step(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)param;
    avr_cycle_count_t now = avr->cycle;
    sim.last_step_cycle = now;
    if (sim.pwm_level) {
        sim.high_cycles += now - sim.pwm_since;
        sim.pwm_since = now;
    }
    double high = (double)sim.high_cycles / (double)sim.step_cycles;
    sim.high_cycles = 0;
    if (high > 1.0) {
        high = 1.0;
    }
    int direction = (sim.dir1 && !sim.dir2) ? 1 : ((sim.dir2 && !sim.dir1) ? -1 : 0);
    motor_plant_step(&sim.plant, sim.supply * direction * high);

    /* one encoder transition per sub-step at most, as a real encoder's edges are spaced;
     * the sub-step of a jump has the jump only */
    long long target = (long long)floor(sim.plant.x[2] * sim.counts_per_rad);
    if (sim.jump_cycle && now >= sim.jump_cycle) {
        sim.jump_cycle = 0;
        sim.jumps++;
        sim.encoder_offset += 2;
        drive_encoder(sim.encoder_count + sim.encoder_offset);
    } else if (target != sim.encoder_count) {
        sim.encoder_count += target > sim.encoder_count ? 1 : -1;
        drive_encoder(sim.encoder_count + sim.encoder_offset);
    }

    /* simavr 1.6 tells uart_pty that the UART has room only when the firmware reads UCSR0A
     * with nothing received; an interrupt-driven firmware never does, and reception stalls
     * after the UART's input FIFO filled once. Say so here, from the simulation thread, and
     * close the gate again so the pty thread does not feed the UART concurrently. */
    if ((++sim.steps & 15u) == 0 && (avr->data[UCSR0B_ADDR] & RXEN0_BIT)) {
        if (!sim.announced) {
            announce_pty();
        }
        avr_raise_irq(sim.uart_xon, 1);
        sim.uart.xon = 0;
    }

    sim.window_signed_high += direction * high * (double)sim.step_cycles;
    sim.window_cycles += sim.step_cycles;
    if (sim.window_cycles >= DUTY_WINDOW_CYCLES) {
        log_duty(now);
    }
    return when + sim.step_cycles;
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

/* Data-space address of a variable of the firmware, or 0. LTO may add a ".lto_priv.N"
 * suffix to a static's name. */
static uint16_t firmware_variable(const elf_firmware_t *fw, const char *name)
{
    size_t n = strlen(name);
    for (uint32_t i = 0; i < fw->symbolcount; i++) {
        const avr_symbol_t *sym = fw->symbol[i];
        if (sym->addr >= 0x800000u && sym->addr < 0x810000u && strncmp(sym->symbol, name, n) == 0
            && (sym->symbol[n] == '\0' || sym->symbol[n] == '.')) {
            return (uint16_t)(sym->addr - 0x800000u);
        }
    }
    return 0;
}

static long firmware_u16(uint16_t addr)
{
    if (addr == 0) {
        return -1;
    }
    return (long)(sim.avr->data[addr] | (sim.avr->data[addr + 1] << 8));
}

static void finish(void)
{
    double sim_s = (double)sim.avr->cycle / FREQUENCY;
    double wall_s = (double)(monotonic_ns() - sim.wall_origin_ns) / 1e9;
    print_isr("sample", &sim.isr_sample);
    print_isr("encoder", &sim.isr_encoder);
    print_isr("uart", &sim.isr_uart);
    fprintf(sim.log, "cpu %.4f\n",
            sim.avr->cycle ? 1.0 - (double)sim.sleep_cycles / (double)sim.avr->cycle : 0.0);
    fprintf(sim.log, "time %.6f %.6f %.6f\n", sim_s, wall_s, (double)sim.lag_dropped_ns / 1e9);
    fprintf(sim.log, "uart %lu %lu\n", sim.rx_bytes, sim.tx_bytes);
    fprintf(sim.log, "encoder %lld\n", sim.encoder_count);
    fprintf(sim.log, "quadrature %u %ld\n", sim.jumps, firmware_u16(sim.fw_quadrature_errors));
    fprintf(sim.log, "rx_overflows %ld\n", firmware_u16(sim.fw_rx_overflows));
    fprintf(sim.log, "watchdog 0x%02x\n", sim.avr->data[WDTCSR_ADDR]);
    fflush(sim.log);
    fflush(stdout);
    /* uart_pty_stop() hangs in simavr 1.6: leave its thread to the exit */
    _exit(0);
}

static void usage(const char *prog)
{
    fprintf(stderr,
            "usage: %s --elf FILE [--pty-file FILE] [--log FILE] [--J kg*m^2] [--b N*m*s]\n"
            "       [--R ohm] [--L H] [--K1 V*s] [--K2 N*m/A] [--supply V] [--cpr counts]\n"
            "       [--step-us us] [--duration s] [--encoder-jump s] [--trace]\n",
            prog);
    exit(2);
}

int main(int argc, char **argv)
{
    /* a small geared hobby motor; the paper's motor is far too slow for kHz sampling */
    motor_params_t p = {.J = 2e-5, .b = 1e-5, .R = 2.0, .L = 2e-3, .K1 = 0.05, .K2 = 0.05};
    const char *elf = NULL, *pty_file = NULL, *log_path = NULL;
    double cpr = 1200, step_us = 4, duration = 0, jump_s = -1;
    sim.supply = 12.0;
    static const struct option options[] = {
        {"elf", required_argument, 0, 'e'}, {"pty-file", required_argument, 0, 'p'},
        {"log", required_argument, 0, 'l'}, {"J", required_argument, 0, 'J'},
        {"b", required_argument, 0, 'b'}, {"R", required_argument, 0, 'R'},
        {"L", required_argument, 0, 'L'}, {"K1", required_argument, 0, '1'},
        {"K2", required_argument, 0, '2'}, {"supply", required_argument, 0, 's'},
        {"cpr", required_argument, 0, 'c'}, {"step-us", required_argument, 0, 'h'},
        {"duration", required_argument, 0, 'd'}, {"trace", no_argument, 0, 't'},
        {"encoder-jump", required_argument, 0, 'j'},
        {0, 0, 0, 0},
    };
    int opt;
    while ((opt = getopt_long(argc, argv, "", options, NULL)) != -1) {
        switch (opt) {
        case 'e': elf = optarg; break;
        case 'p': pty_file = optarg; break;
        case 'l': log_path = optarg; break;
        case 'J': p.J = atof(optarg); break;
        case 'b': p.b = atof(optarg); break;
        case 'R': p.R = atof(optarg); break;
        case 'L': p.L = atof(optarg); break;
        case '1': p.K1 = atof(optarg); break;
        case '2': p.K2 = atof(optarg); break;
        case 's': sim.supply = atof(optarg); break;
        case 'c': cpr = atof(optarg); break;
        case 'h': step_us = atof(optarg); break;
        case 'd': duration = atof(optarg); break;
        case 't': sim.trace = 1; break;
        case 'j': jump_s = atof(optarg); break;
        default: usage(argv[0]);
        }
    }
    if (!elf) {
        usage(argv[0]);
    }
    sim.step_cycles = (avr_cycle_count_t)llround(step_us * FREQUENCY / 1e6);
    if (sim.step_cycles < 16 || cpr < 1 || sim.supply <= 0
        || motor_plant_init(&sim.plant, &p, (double)sim.step_cycles / FREQUENCY) != 0) {
        fprintf(stderr, "uno-sim: need J, R, L, K2 > 0, b, K1 >= 0, supply > 0, cpr >= 1 and "
                        "--step-us >= 1\n");
        return 2;
    }
    sim.counts_per_rad = cpr / (2.0 * M_PI);
    if (jump_s >= 0) {
        /* at least one sub-step in: cycle 0 means no jump */
        sim.jump_cycle = (avr_cycle_count_t)llround(jump_s * FREQUENCY);
        if (sim.jump_cycle < sim.step_cycles) {
            sim.jump_cycle = sim.step_cycles;
        }
    }
    sim.log = log_path ? fopen(log_path, "w") : stderr;
    if (!sim.log) {
        perror(log_path);
        return 2;
    }
    setvbuf(sim.log, NULL, _IOLBF, 0);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "uno-sim: cannot read firmware %s (build it with make -C firmware)\n", elf);
        return 2;
    }
    strcpy(fw.mmcu, "atmega328p");
    sim.fw_quadrature_errors = firmware_variable(&fw, "quadrature_errors");
    sim.fw_rx_overflows = firmware_variable(&fw, "rx_overflows");
    fw.frequency = FREQUENCY;
    avr_t *avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) {
        fprintf(stderr, "uno-sim: simavr has no atmega328p\n");
        return 2;
    }
    sim.avr = avr;
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->frequency = FREQUENCY;
    avr->sleep = on_sleep;

    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 6), on_pwm_pin, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('0'), TIMER_IRQ_OUT_COMP),
                            on_oc0a, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 7), on_dir1, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0), on_dir2, NULL);
    sim.enc_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
    sim.enc_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 3);
    drive_encoder(0);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, TIMER1_COMPA_VECTOR) + AVR_INT_IRQ_RUNNING,
                            on_isr, &sim.isr_sample);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, INT0_VECTOR) + AVR_INT_IRQ_RUNNING, on_isr,
                            &sim.isr_encoder);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, INT1_VECTOR) + AVR_INT_IRQ_RUNNING, on_isr,
                            &sim.isr_encoder);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, USART_RX_VECTOR) + AVR_INT_IRQ_RUNNING,
                            on_isr, &sim.isr_uart);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, USART_UDRE_VECTOR) + AVR_INT_IRQ_RUNNING,
                            on_isr, &sim.isr_uart);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT),
                            on_uart_rx, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart_tx, NULL);

    uart_pty_init(avr, &sim.uart);
    uart_pty_connect(&sim.uart, '0');
    sim.uart_xon = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON);
    sim.uart.xon = 0;

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);

    sim.wall_start_ns = sim.wall_origin_ns = monotonic_ns();
    avr_cycle_timer_register(avr, sim.step_cycles, on_step, NULL);

    sim.pty_file = pty_file;

    avr_cycle_count_t end = duration > 0 ? (avr_cycle_count_t)(duration * FREQUENCY) : 0;
    unsigned long iterations = 0;
    while (!stop_requested) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(sim.log, "cpu stopped state %d\n", state);
            break;
        }
        if ((++iterations & 4095u) == 0) {
            pace();
            if (avr->cycle - sim.last_step_cycle > 16 * sim.step_cycles) {
                /* a watchdog reset clears cycle timers: the motor keeps turning */
                fprintf(sim.log, "reset %llu\n", cycles_to_us(avr->cycle));
                sim.last_step_cycle = avr->cycle;
                avr_cycle_timer_register(avr, sim.step_cycles, on_step, NULL);
            }
        }
        if (end && avr->cycle >= end) {
            break;
        }
    }
    finish();
    return 0;
}

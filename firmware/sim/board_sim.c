/*
 * ubswarm-sim: the ubswarm firmware on a simulated Arduino Uno (simavr), with the world around it.
 *
 *   ubswarm-sim FIRMWARE.elf [--uid HEX16] [--link PATH]
 *
 * The UART is bridged to a pseudo-terminal (simavr's uart_pty); open it like a real port at
 * 115200 baud.  On start it prints, on stdout, `pty /dev/pts/N` then `ready`.  With --link
 * it also points PATH (a symlink, replaced atomically) at the pty, as /dev/serial/by-id/ does
 * for a real board, so a restarted simulator is found at the same path.  --uid presets the
 * board's unique id in EEPROM (16 hex digits).
 *
 * Control channel: one command per line on stdin, one reply line on stdout (`ok ...` or
 * `err <why>`); EOF on stdin or `quit` stops the simulator.  Pins are Arduino pin numbers
 * (14..19 = A0..A5).
 *
 *   attach PIN KIND [METRES]  KIND: ultrasonic | servo (digital pins), sonar | infrared (analog)
 *   detach PIN                nothing on PIN any more
 *   distance PIN METRES       what the ranger on PIN sees
 *   press | release           hold the poll button (D2 to GND) down, or let it go
 *   click                     press, and release 50 ms of simulated time later
 *   servo PIN                 -> ok servo PIN PULSE_US PERIOD_US PULSES  (the PWM read back)
 *   cycles                    -> ok cycles CYCLE HZ CYCLES_PER_UART_BYTE
 *   timing                    -> ok timing NRX NTX, then NRX lines `rx FIRST LAST` and NTX
 *                                lines `tx FIRST LAST`: simulated cycles at which each frame's
 *                                first byte and its 0x00 delimiter crossed the UART (host to
 *                                board = rx, board to host = tx); the log is then cleared
 *   quit
 *
 * The world, per pin: a servo loads its line (reads low against the pull-up); an ultrasonic
 * ranger answers the end of a trigger pulse, 200 us later, with an echo as wide as the
 * sound's round trip at 343 m/s; a sonar outputs Vcc/512 per inch (MaxBotix LV-EZ analog);
 * an infra-red ranger outputs V = (27.728 / cm) ^ (1 / 1.2045) volts (Sharp GP2Y0A21 fit);
 * an empty pin follows its pull-up (and floats, keeping its level, without one).
 */
#include <errno.h>
#include <fcntl.h>
#include <libgen.h>
#include <math.h>
#include <pthread.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_eeprom.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "sim_time.h"
#include "uart_pty.h"

enum { K_NONE, K_ULTRASONIC, K_SERVO, K_INFRARED, K_SONAR };
static const char* KIND_NAMES[] = {"none", "ultrasonic", "servo", "infrared", "sonar"};

#define NPINS 20
#define SCAN_PIN 2
#define POLL_US 20
#define CMD_US 100
#define ECHO_HOLDOFF_US 200
#define MAX_TIMING 200000

/* ATmega328P data-space addresses */
#define R_DDRB 0x24
#define R_PORTB 0x25
#define R_DDRC 0x27
#define R_PORTC 0x28
#define R_DDRD 0x2A
#define R_PORTD 0x2B
#define R_UCSR0A 0xC0
#define R_UBRR0L 0xC4
#define R_UBRR0H 0xC5

typedef struct {
    int kind;
    double metres;
    int level;        /* the level the world drives, -1: not driven yet */
    int adc_mv;       /* for analog pins, -1: not set yet */
    int echoing;      /* an echo is under way */
    int out_level;    /* last level the firmware wrote to PORT */
    avr_cycle_count_t rise, last_rise;
    uint32_t pulse_us, period_us, pulses;
} pin_t;

static avr_t* avr;
static uart_pty_t pty;
static pin_t pins[NPINS];
static avr_irq_t* pin_irq[NPINS];
static avr_irq_t* adc_irq[6];
static int button_down = 0;
static volatile int quit = 0;

static avr_cycle_count_t rx_log[MAX_TIMING][2], tx_log[MAX_TIMING][2];
static int rx_n = 0, tx_n = 0, rx_open = 0, tx_open = 0;

static pthread_mutex_t q_lock = PTHREAD_MUTEX_INITIALIZER;
static char* queue[64];
static int q_head = 0, q_tail = 0;

static int port_of(int pin, int* bit, int* ddr, int* port) {
    if (pin < 8) { *bit = pin; *ddr = R_DDRD; *port = R_PORTD; return 'D'; }
    if (pin < 14) { *bit = pin - 8; *ddr = R_DDRB; *port = R_PORTB; return 'B'; }
    *bit = pin - 14; *ddr = R_DDRC; *port = R_PORTC; return 'C';
}

static void drive(int pin, int level);

static int is_output(int pin) {
    int bit, ddr, port;
    port_of(pin, &bit, &ddr, &port);
    return (avr->data[ddr] >> bit) & 1;
}


/* The world drives a line: an "external pull" in simavr's terms, so that the firmware's
   writes to other bits of the same PORT register do not glitch this input. */
static uint8_t ext_mask[3], ext_value[3];
static void drive(int pin, int level) {
    int bit, ddr, port;
    int name = port_of(pin, &bit, &ddr, &port);
    int k = name == 'B' ? 0 : name == 'C' ? 1 : 2;
    uint8_t mask = ext_mask[k] | (uint8_t)(1 << bit);
    uint8_t value = level ? (ext_value[k] | (uint8_t)(1 << bit)) : (ext_value[k] & (uint8_t)~(1 << bit));
    if (mask != ext_mask[k] || value != ext_value[k]) {
        ext_mask[k] = mask;
        ext_value[k] = value;
        avr_ioport_external_t e = {.name = (unsigned long)name, .mask = mask, .value = value};
        avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(name), &e);
    }
    if (pins[pin].level == level) return;
    pins[pin].level = level;
    avr_raise_irq(pin_irq[pin], level);
}

static int sensor_mv(const pin_t* p) {
    double m = p->metres;
    if (p->kind == K_SONAR) {
        double inches = m / 0.0254;
        if (inches < 6) inches = 6;
        if (inches > 254) inches = 254;
        return (int)lround(5000.0 / 512.0 * inches);
    }
    double cm = m * 100.0;
    if (cm < 10) cm = 10;
    if (cm > 80) cm = 80;
    return (int)lround(1000.0 * pow(27.728 / cm, 1.0 / 1.2045));
}

/* What the world does to one pin, given the port's DDR and PORT registers (the new values
   when called from a register write, before simavr recomputes the pins). */
static void update_pin(int pin, uint8_t ddr, uint8_t port) {
    int bit, d, pt;
    port_of(pin, &bit, &d, &pt);
    int output = (ddr >> bit) & 1;
    int pulled = !output && ((port >> bit) & 1);
    pin_t* p = &pins[pin];
    if (pin >= 14) {
        int mv = p->adc_mv;
        if (p->kind == K_SONAR || p->kind == K_INFRARED) mv = sensor_mv(p);
        else mv = pulled ? 5000 : 0;
        if (mv != p->adc_mv) {
            p->adc_mv = mv;
            avr_raise_irq(adc_irq[pin - 14], (uint32_t)mv);
        }
        return;
    }
    if (output || p->echoing || pin < 2) return;
    if (pin == SCAN_PIN) drive(pin, button_down ? 0 : 1);  /* the button board has its own pull-up */
    else if (p->kind == K_SERVO || p->kind == K_ULTRASONIC) drive(pin, 0);
    else drive(pin, pulled);  /* an empty line follows the pull-up, else reads low */
}

static void update_port(int name, uint8_t ddr, uint8_t port) {
    int first = name == 'D' ? 0 : name == 'B' ? 8 : 14, last = name == 'D' ? 7 : name == 'B' ? 13 : 19;
    for (int pin = first; pin <= last; ++pin) update_pin(pin, ddr, port);
}

static void update_all(void) {
    update_port('D', avr->data[R_DDRD], avr->data[R_PORTD]);
    update_port('B', avr->data[R_DDRB], avr->data[R_PORTB]);
    update_port('C', avr->data[R_DDRC], avr->data[R_PORTC]);
}

static int reg_of(int name, int want_ddr) {
    if (name == 'B') return want_ddr ? R_DDRB : R_PORTB;
    if (name == 'C') return want_ddr ? R_DDRC : R_PORTC;
    return want_ddr ? R_DDRD : R_PORTD;
}

static void port_written(struct avr_irq_t* irq, uint32_t value, void* param) {
    (void)irq;
    int name = (int)(intptr_t)param;
    update_port(name, avr->data[reg_of(name, 1)], (uint8_t)value);
}

static void ddr_written(struct avr_irq_t* irq, uint32_t value, void* param) {
    (void)irq;
    int name = (int)(intptr_t)param;
    update_port(name, (uint8_t)value, avr->data[reg_of(name, 0)]);
}

/* a backstop: re-assert the world every POLL_US of simulated time */
static avr_cycle_count_t world_poll(avr_t* a, avr_cycle_count_t when, void* param) {
    (void)a; (void)param;
    update_all();
    return when + avr_usec_to_cycles(avr, POLL_US);
}

static avr_cycle_count_t echo_fall(avr_t* a, avr_cycle_count_t when, void* param) {
    (void)a;
    int pin = (int)(intptr_t)param;
    drive(pin, 0);
    pins[pin].echoing = 0;
    return 0;
}

static avr_cycle_count_t echo_rise(avr_t* a, avr_cycle_count_t when, void* param) {
    (void)a;
    int pin = (int)(intptr_t)param;
    if (pins[pin].kind != K_ULTRASONIC) { pins[pin].echoing = 0; return 0; }
    drive(pin, 1);
    double us = pins[pin].metres * 2.0 / 343.0 * 1e6;
    avr_cycle_timer_register(avr, avr_usec_to_cycles(avr, (uint32_t)lround(us)), echo_fall, param);
    return 0;
}

/* the firmware changed an output: trigger pulses, servo pulses */
static void pin_changed(struct avr_irq_t* irq, uint32_t value, void* param) {
    (void)irq;
    int pin = (int)(intptr_t)param;
    pin_t* p = &pins[pin];
    p->level = value ? 1 : 0;  /* the PIN bit now holds this (ours, or the firmware's PORT write) */
    if (!is_output(pin)) return;  /* our own drive, or a pull-up change */
    int prev = p->out_level;
    p->out_level = value ? 1 : 0;
    if (prev == p->out_level) return;
    if (p->kind == K_SERVO) {
        if (value) {
            if (p->rise) p->period_us = (uint32_t)avr_cycles_to_usec(avr, avr->cycle - p->rise);
            p->rise = avr->cycle;
        } else if (p->rise) {
            p->pulse_us = (uint32_t)avr_cycles_to_usec(avr, avr->cycle - p->rise);
            p->pulses++;
        }
    } else if (p->kind == K_ULTRASONIC && !value && !p->echoing) {
        p->echoing = 1;
        p->level = 0;
        avr_cycle_timer_register_usec(avr, ECHO_HOLDOFF_US, echo_rise, param);
    }
}

static void log_byte(avr_cycle_count_t log[][2], int* n, int* open, uint32_t value) {
    if (*n >= MAX_TIMING) return;
    if (!*open && value != 0) {
        log[*n][0] = avr->cycle;
        *open = 1;
    } else if (*open && value == 0) {
        log[*n][1] = avr->cycle;
        (*n)++;
        *open = 0;
    }
}

static void uart_in(struct avr_irq_t* irq, uint32_t value, void* param) {
    (void)irq; (void)param;
    log_byte(rx_log, &rx_n, &rx_open, value & 0xFF);
}

static void uart_out(struct avr_irq_t* irq, uint32_t value, void* param) {
    (void)irq; (void)param;
    log_byte(tx_log, &tx_n, &tx_open, value & 0xFF);
}

static avr_cycle_count_t release_button(avr_t* a, avr_cycle_count_t when, void* param) {
    (void)a; (void)when; (void)param;
    button_down = 0;
    return 0;
}

static int parse_pin(const char* s, int* pin) {
    char* end;
    long v = strtol(s ? s : "", &end, 10);
    if (!s || *end || v < 2 || v >= NPINS) return 0;
    *pin = (int)v;
    return 1;
}

static void command(char* line) {
    char* argv[4] = {0};
    int argc = 0;
    for (char* tok = strtok(line, " \t\r\n"); tok && argc < 4; tok = strtok(NULL, " \t\r\n")) argv[argc++] = tok;
    if (!argc) return;
    int pin;
    const char* c = argv[0];
    if (!strcmp(c, "attach") || !strcmp(c, "distance")) {
        if (!parse_pin(argv[1], &pin)) { printf("err %s: give a pin 2..19\n", c); return; }
        int kind = pins[pin].kind;
        const char* m = argv[2];
        if (!strcmp(c, "attach")) {
            kind = -1;
            for (int k = 1; k <= K_SONAR; ++k)
                if (argv[2] && !strcmp(argv[2], KIND_NAMES[k])) kind = k;
            if (kind < 0) { printf("err attach: kind must be ultrasonic, servo, sonar or infrared\n"); return; }
            int analog = kind == K_SONAR || kind == K_INFRARED;
            if (analog != (pin >= 14)) { printf("err attach: %s needs %s pin\n", argv[2], analog ? "an analog (14..19)" : "a digital (3..13)"); return; }
            m = argv[3];
        }
        double metres = pins[pin].metres;
        if (m) {
            char* end;
            metres = strtod(m, &end);
            if (*end || metres < 0 || metres > 10) { printf("err %s: metres must be 0..10\n", c); return; }
        }
        pins[pin].kind = kind;
        pins[pin].metres = metres;
        pins[pin].pulses = 0;
        printf("ok %s %d %s %.4f\n", c, pin, KIND_NAMES[kind], metres);
    } else if (!strcmp(c, "detach")) {
        if (!parse_pin(argv[1], &pin)) { printf("err detach: give a pin 2..19\n"); return; }
        pins[pin].kind = K_NONE;
        printf("ok detach %d\n", pin);
    } else if (!strcmp(c, "press") || !strcmp(c, "release") || !strcmp(c, "click")) {
        button_down = strcmp(c, "release") != 0;
        if (!strcmp(c, "click")) avr_cycle_timer_register_usec(avr, 50000, release_button, NULL);
        printf("ok %s\n", c);
    } else if (!strcmp(c, "servo")) {
        if (!parse_pin(argv[1], &pin)) { printf("err servo: give a pin 2..13\n"); return; }
        printf("ok servo %d %u %u %u\n", pin, pins[pin].pulse_us, pins[pin].period_us, pins[pin].pulses);
    } else if (!strcmp(c, "cycles")) {
        unsigned ubrr = avr->data[R_UBRR0L] | ((avr->data[R_UBRR0H] & 0x0F) << 8);
        unsigned div = (avr->data[R_UCSR0A] & 0x02) ? 8 : 16;
        printf("ok cycles %llu %u %u\n", (unsigned long long)avr->cycle, avr->frequency, 10 * div * (ubrr + 1));
    } else if (!strcmp(c, "timing")) {
        printf("ok timing %d %d\n", rx_n, tx_n);
        for (int i = 0; i < rx_n; ++i) printf("rx %llu %llu\n", (unsigned long long)rx_log[i][0], (unsigned long long)rx_log[i][1]);
        for (int i = 0; i < tx_n; ++i) printf("tx %llu %llu\n", (unsigned long long)tx_log[i][0], (unsigned long long)tx_log[i][1]);
        rx_n = tx_n = 0;
    } else if (!strcmp(c, "quit")) {
        printf("ok quit\n");
        fflush(stdout);
        quit = 1;
    } else {
        printf("err unknown command %s; use attach, detach, distance, press, release, click, servo, cycles, timing, quit\n", c);
    }
    fflush(stdout);
}

static avr_cycle_count_t command_poll(avr_t* a, avr_cycle_count_t when, void* param) {
    (void)a; (void)param;
    int any = 0;
    for (;;) {
        pthread_mutex_lock(&q_lock);
        char* line = q_head != q_tail ? queue[q_head] : NULL;
        if (line) q_head = (q_head + 1) % 64;
        pthread_mutex_unlock(&q_lock);
        if (!line) break;
        command(line);
        free(line);
        any = 1;
    }
    if (any) update_all();
    return when + avr_usec_to_cycles(avr, CMD_US);
}

static void* stdin_reader(void* arg) {
    (void)arg;
    char buf[512];
    while (fgets(buf, sizeof buf, stdin)) {
        for (;;) {
            pthread_mutex_lock(&q_lock);
            int full = (q_tail + 1) % 64 == q_head;
            if (!full) {
                queue[q_tail] = strdup(buf);
                q_tail = (q_tail + 1) % 64;
            }
            pthread_mutex_unlock(&q_lock);
            if (!full) break;
            usleep(1000);
        }
    }
    /* EOF: whoever drove us is gone; finish what was asked, then stop */
    pthread_mutex_lock(&q_lock);
    queue[q_tail] = strdup("quit");
    q_tail = (q_tail + 1) % 64;
    pthread_mutex_unlock(&q_lock);
    return NULL;
}

static int link_pty(const char* link, const char* target) {
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.%d.tmp", link, (int)getpid());
    unlink(tmp);
    if (symlink(target, tmp) != 0 || rename(tmp, link) != 0) {
        fprintf(stderr, "ubswarm-sim: cannot link %s to %s: %s\n", link, target, strerror(errno));
        return 0;
    }
    return 1;
}

static void on_signal(int sig) {
    (void)sig;
    quit = 1;
}

static void usage(void) {
    fprintf(stderr, "usage: ubswarm-sim FIRMWARE.elf [--uid HEX16] [--link PATH]\n");
    exit(2);
}

int main(int argc, char** argv) {
    const char* elf = NULL;
    const char* link = NULL;
    const char* uid = NULL;
    for (int i = 1; i < argc; ++i) {
        if (!strcmp(argv[i], "--link") && i + 1 < argc) link = argv[++i];
        else if (!strcmp(argv[i], "--uid") && i + 1 < argc) uid = argv[++i];
        else if (argv[i][0] == '-') usage();
        else elf = argv[i];
    }
    if (!elf) usage();
    setvbuf(stdout, NULL, _IOLBF, 0);
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;  /* also how uart_pty_stop interrupts its thread */
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "ubswarm-sim: cannot read firmware %s; build it with make -C firmware\n", elf);
        return 2;
    }
    strcpy(fw.mmcu, "atmega328p");
    fw.frequency = 16000000;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) {
        fprintf(stderr, "ubswarm-sim: simavr does not know %s\n", fw.mmcu);
        return 2;
    }
    avr_init(avr);
    avr->log = 1;
    avr_load_firmware(avr, &fw);
    avr->vcc = avr->avcc = avr->aref = 5000;

    if (uid) {
        uint8_t id[8];
        if (strlen(uid) != 16) { fprintf(stderr, "ubswarm-sim: --uid takes 16 hex digits\n"); return 2; }
        for (int i = 0; i < 8; ++i) {
            char byte[3] = {uid[2 * i], uid[2 * i + 1], 0};
            char* end;
            id[i] = (uint8_t)strtol(byte, &end, 16);
            if (*end) { fprintf(stderr, "ubswarm-sim: --uid takes 16 hex digits\n"); return 2; }
        }
        avr_eeprom_desc_t ee = {.ee = id, .offset = 0, .size = 8};
        avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &ee);
    }

    for (int pin = 0; pin < NPINS; ++pin) {
        int bit, ddr, port;
        int name = port_of(pin, &bit, &ddr, &port);
        pins[pin].level = -1;
        pins[pin].adc_mv = -1;
        pin_irq[pin] = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(name), bit);
        avr_irq_register_notify(pin_irq[pin], pin_changed, (void*)(intptr_t)pin);
    }
    const char names[3] = {'B', 'C', 'D'};
    for (int k = 0; k < 3; ++k) {
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(names[k]), IOPORT_IRQ_REG_PORT), port_written, (void*)(intptr_t)names[k]);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(names[k]), IOPORT_IRQ_DIRECTION_ALL), ddr_written, (void*)(intptr_t)names[k]);
    }
    for (int k = 0; k < 6; ++k) adc_irq[k] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + k);
    drive(SCAN_PIN, 1);  /* the button's pull-up holds D2 high */

    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), uart_in, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    /* raw line discipline on the pty, before anyone opens it: no echo, no line editing */
    int s = open(pty.pty.slavename, O_RDWR | O_NOCTTY);
    if (s >= 0) {
        struct termios tio;
        tcgetattr(s, &tio);
        cfmakeraw(&tio);
        tcsetattr(s, TCSANOW, &tio);
        close(s);
    }
    if (link && !link_pty(link, pty.pty.slavename)) return 2;

    avr_cycle_timer_register_usec(avr, POLL_US, world_poll, NULL);
    avr_cycle_timer_register_usec(avr, CMD_US, command_poll, NULL);
    pthread_t reader;
    pthread_create(&reader, NULL, stdin_reader, NULL);

    printf("pty %s\n", pty.pty.slavename);
    printf("ready\n");
    fflush(stdout);
    int state = cpu_Running;
    while (!quit && state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);
    if (state == cpu_Crashed) fprintf(stderr, "ubswarm-sim: the firmware crashed at pc %#x\n", avr->pc);
    /* not uart_pty_stop(): its SIGINT to the pty thread can miss the thread's select and hang
       the join; exiting closes the pty, which is what a board's host sees as an unplug */
    if (link) unlink(link);
    fflush(stdout);
    return state == cpu_Crashed ? 1 : 0;
}

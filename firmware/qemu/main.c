/* main.c - the QEMU smoke-test port of the board firmware: lm3s6965evb with a Cortex-M4F
 * (qemu-system-arm -M lm3s6965evb -cpu cortex-m4), UART0 (PL011) = the wire to ambd
 * (-serial pty), UART1 = a text log of the board's health (-serial file:...), SysTick = the
 * sample clock, and a synthetic sample source in place
 * of the ADCs: a runout at AMB_SPIN_HZ (50 Hz, 3,000 rpm) plus half the correction the board applies, and a
 * once-per-revolution tach edge.  tests/e2e/test_firmware_qemu.py runs it against ambd.
 *
 * Why this machine: QEMU's PL011 model receives up to its 16-byte FIFO per turn of QEMU's
 * event loop; the CMSDK UART of the mps2 boards takes one byte per turn, ~11 kB/s here, far
 * below the 33 kB/s of commands at 500 Hz.
 *
 * The log line, every 0.25 s of board time (fields are integers):
 *   amb t_ms=.. samples=.. sent=.. cmds=.. applied=.. bad=.. stale=.. arms=.. disarms=..
 *       late=.. fresh=.. bridged=.. unbridged=.. armed=.. tripped=.. trips=.. fades=..
 *       fading=.. out_uv=.. (the largest |correction| applied, microvolts) */
#include <stdint.h>

#include "amb_fw.h"
#include "amb_hal.h"
#include "cm4.h"

#ifndef AMB_FS
#define AMB_FS 2000u
#endif
#ifndef AMB_SELFTEST
#define AMB_SELFTEST 0
#endif
#ifndef AMB_SPIN_HZ
#define AMB_SPIN_HZ 50u                       /* the synthetic rotor: 3,000 rpm */
#endif
#ifndef SYSCLK
#define SYSCLK 12000000u                      /* QEMU lm3s6965evb: the SysTick clock at reset */
#endif
#define PERIOD_NS (1000000000u / AMB_FS)
#define UART0 0x4000C000u                     /* PL011 (Stellaris LM3S6965 data sheet, 13) */
#define UART1 0x4000D000u
#define UART_DR(b) REG32((b) + 0x000u)
#define UART_FR(b) REG32((b) + 0x018u)
#define UART_IBRD(b) REG32((b) + 0x024u)
#define UART_FBRD(b) REG32((b) + 0x028u)
#define UART_LCRH(b) REG32((b) + 0x02Cu)
#define UART_CR(b) REG32((b) + 0x030u)
#define UART_IMSC(b) REG32((b) + 0x038u)
#define UART_ICR(b) REG32((b) + 0x044u)
#define UART_FR_RXFE (1u << 4)
#define UART_FR_TXFF (1u << 5)
#define UART_LCRH_FEN (1u << 4)
#define UART_LCRH_8BIT (3u << 5)
#define UART_CR_EN ((1u << 0) | (1u << 8) | (1u << 9))   /* UARTEN, TXE, RXE */
#define UART_INT_RX ((1u << 4) | (1u << 6))             /* RX, RX timeout */
#define IRQ_UART0 5u
#define SCB_ICSR REG32(0xE000ED04u)
#define ICSR_PENDSTSET (1u << 26)

static amb_fw_t fw;
static volatile uint32_t ticks;               /* sample-clock interrupts */

/* --- the HAL: clock, synthetic ADC, DAC into the synthetic plant, UART rings ---------------- */
int64_t hal_now_ns(void)
{
    uint32_t t, cvr, pend;
    do {
        t = ticks;
        cvr = SYST_CVR;
        pend = SCB_ICSR & ICSR_PENDSTSET;
    } while (t != ticks);
    int64_t ns = (int64_t)t * PERIOD_NS + (int64_t)(SYST_RVR - cvr) * (1000000000 / SYSCLK);
    if (pend && t == ticks)
        ns += PERIOD_NS;                      /* a tick not yet taken (interrupts masked) */
    return ns;
}

static float dac_v[4];
static float ph_c = 1.0f, ph_s;               /* the runout's phasor */
static float rot_c, rot_s;
static uint16_t tach_edges;
static int64_t tach_last = -1;

static float cos_series(float x)              /* |x| < 0.5: enough terms for float32 */
{
    float x2 = x * x;
    return 1.0f - x2 / 2.0f * (1.0f - x2 / 12.0f * (1.0f - x2 / 30.0f * (1.0f - x2 / 56.0f)));
}
static float sin_series(float x)
{
    float x2 = x * x;
    return x * (1.0f - x2 / 6.0f * (1.0f - x2 / 20.0f * (1.0f - x2 / 42.0f * (1.0f - x2 / 72.0f))));
}

void hal_adc_read(float sensor[4], float control[4], float *tach)
{
    float prev_s = ph_s;
    float c = ph_c * rot_c - ph_s * rot_s, s = ph_s * rot_c + ph_c * rot_s;
    float g = 1.5f - 0.5f * (c * c + s * s);  /* keep the phasor on the unit circle */
    ph_c = c * g;
    ph_s = s * g;
    const float ph[4][2] = {{1.0f, 0.0f}, {0.0f, 1.0f}, {-1.0f, 0.0f}, {0.0f, -1.0f}};
    for (int a = 0; a < 4; a++) {
        sensor[a] = 0.385f * (ph_c * ph[a][0] - ph_s * ph[a][1]) + 0.5f * dac_v[a];
        control[a] = 1.41f * sensor[a] + dac_v[a];
    }
    if (prev_s < 0.0f && ph_s >= 0.0f) {
        tach_edges++;                         /* the phasor crossed 0 upwards: one revolution */
        tach_last = hal_now_ns();
    }
    *tach = ph_s >= 0.0f && ph_c > 0.7f ? 5.0f : 0.0f;
}

static float max_out;
static uint32_t isr_ct_sum, isr_ct_max, isr_n, cmd_ct_sum, cmd_ct_max, cmd_n;

void hal_dac_write(const float corr[4])
{
    for (int a = 0; a < 4; a++) {
        dac_v[a] = corr[a];
        float m = corr[a] < 0.0f ? -corr[a] : corr[a];
        if (m > max_out)
            max_out = m;
    }
}

void hal_tach_capture(uint16_t *edges, int64_t *last_edge_ns)
{
    *edges = tach_edges;
    *last_edge_ns = tach_last;
}

uint16_t hal_pid_off_bits(void) { return 0; }

#define AMB_UART_RING 2048u
#include "uart_ring.h"
static amb_ring_t tx;                         /* head: the sample ISR, tail: the main loop */

size_t hal_uart_tx_room(void) { return ring_room(&tx); }

void hal_uart_write(const uint8_t *p, size_t n) { ring_write(&tx, p, n); }

/* receive: the UART0 RX interrupt moves each byte into a ring; the main loop sleeps (WFI)
 * when there is nothing to do, so QEMU's event loop is free to deliver the next byte */
static amb_ring_t rx;
static volatile uint32_t rx_dropped;

void UART0_IRQHandler(void)
{
    UART_ICR(UART0) = UART_INT_RX;
    while (!(UART_FR(UART0) & UART_FR_RXFE)) {
        if (!ring_put(&rx, (uint8_t)UART_DR(UART0)))
            rx_dropped++;
    }
}

size_t hal_uart_read(uint8_t *p, size_t n) { return ring_read(&rx, p, n); }

int hal_can_send(uint32_t id, const uint8_t *data, size_t len)
{
    (void)id; (void)data; (void)len;
    return 0;                                 /* no CAN on this machine */
}

/* --- the log on UART1 ------------------------------------------------------------------------ */
static void log_ch(char c)
{
    while (UART_FR(UART1) & UART_FR_TXFF)
        ;
    UART_DR(UART1) = (uint8_t)c;
}
static void log_str(const char *s)
{
    while (*s)
        log_ch(*s++);
}
static void log_kv(const char *k, uint32_t v)
{
    char b[11];
    int n = 0;
    do {
        b[n++] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    log_ch(' ');
    log_str(k);
    log_ch('=');
    while (n)
        log_ch(b[--n]);
}

static void report(uint32_t t_ms)
{
    irq_off();
    amb_health_t h = fw.health;
    amb_wd_t *wd = &fw.wd;
    uint32_t fresh = wd->periods_fresh, br = wd->periods_bridged, ub = wd->periods_unbridged;
    uint32_t armed = wd->armed, tripped = wd->tripped, trips = wd->trips, fades = wd->trip_fades;
    uint32_t fading = wd->fading;
    uint32_t out_uv = (uint32_t)(max_out * 1e6f);
    max_out = 0.0f;
    irq_on();
    uint32_t bad = 0;
    for (int k = 0; k < AMB_N_STATUS; k++)
        bad += h.cmds_bad[k];
    log_str("amb");
    log_kv("t_ms", t_ms);
    log_kv("samples", h.samples_made);
    log_kv("sent", h.samples_sent);
    log_kv("cmds", h.cmds_ok);
    log_kv("applied", h.cmds_applied);
    log_kv("bad", bad);
    log_kv("stale", h.cmds_stale);
    log_kv("arms", h.arms);
    log_kv("disarms", h.disarms);
    log_kv("late", h.late_periods);
    log_kv("fresh", fresh);
    log_kv("bridged", br);
    log_kv("unbridged", ub);
    log_kv("armed", armed);
    log_kv("tripped", tripped);
    log_kv("trips", trips);
    log_kv("fades", fades);
    log_kv("fading", fading);
    log_kv("out_uv", out_uv);
    log_kv("isr_n", isr_n);
    log_kv("isr_ct_sum", isr_ct_sum);
    log_kv("isr_ct_max", isr_ct_max);
    log_kv("cmd_n", cmd_n);
    log_kv("cmd_ct_sum", cmd_ct_sum);
    log_kv("cmd_ct_max", cmd_ct_max);
    log_str("\n");
}

/* --- interrupts and the main loop ----------------------------------------------------------- */
/* cost: SysTick counts (SYSCLK) spent in the sample interrupt and in applying commands.  Under
 * qemu -icount shift=0 the virtual clock advances 1 ns per instruction, so a count is
 * 1e9 / SYSCLK instructions (make -C firmware qemu-cost). */

static uint32_t elapsed(uint32_t c0, uint32_t c1)   /* SysTick counts down, reloads at 0 */
{
    return c0 >= c1 ? c0 - c1 : c0 + SYST_RVR + 1u - c1;
}

void SysTick_Handler(void)
{
    uint32_t c0 = SYST_CVR;
    ticks++;
    amb_fw_on_sample_clock(&fw);
    amb_fw_pump_tx(&fw);
    uint32_t d = elapsed(c0, SYST_CVR);
    isr_ct_sum += d;
    isr_n++;
    if (d > isr_ct_max)
        isr_ct_max = d;
}

static void apply_timed(amb_fw_t *f, const amb_cmd_t *c)
{
    irq_off();
    uint32_t c0 = SYST_CVR;
    amb_fw_apply(f, c, hal_now_ns());
    uint32_t d = elapsed(c0, SYST_CVR);
    irq_on();
    cmd_ct_sum += d;
    cmd_n++;
    if (d > cmd_ct_max)
        cmd_ct_max = d;
}

#if AMB_SELFTEST
/* A PC in the firmware: answers each sample with a version-3 command (corrections, 4 rows of
 * predictions, rot), skips every 10th, is silent for 200 periods every 5,000 (a trip, then a
 * re-arm): the board's work per sample with commands, for the cost measurement. */
static void put16(uint8_t *p, uint32_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v) { put16(p, v); put16(p + 2, v >> 16); }
static void putf(uint8_t *p, float f) { uint32_t u; __builtin_memcpy(&u, &f, 4); put32(p, u); }

static void selftest_command(uint32_t n)
{
    uint32_t phase = n % 5000u;
    if (phase >= 4800u || n % 10u == 9u)
        return;
    static uint8_t f[AMB_COMMAND_FRAME_LEN];
    f[0] = 0xA5; f[1] = 0x5A; f[2] = 3; f[3] = AMB_TYPE_COMMAND;
    put32(f + 4, n);
    for (int a = 0; a < 4; a++)
        putf(f + 8 + 4 * a, ph_c * 0.9f);
    f[24] = phase == 0 ? AMB_CMD_ARM : 0;
    f[25] = 0;                                /* lead 1 */
    put16(f + 26, 0);
    for (int i = 0; i < AMB_N_AHEAD; i++)
        put16(f + 28 + 2 * i, (uint32_t)(int32_t)(100 * i - 700));
    putf(f + 60, rot_c);
    put16(f + 64, amb_crc16(f + 2, 62));
    amb_parser_feed(&fw.parser, f, sizeof f);
}
#endif


int main(void)
{
    const float w = 2.0f * 3.14159265f * (float)AMB_SPIN_HZ / (float)AMB_FS;
    rot_c = cos_series(w);
    rot_s = sin_series(w);
    amb_fw_init(&fw, (float)AMB_FS, AMB_WATCHDOG_DEFAULT_NS, 0.020f, AMB_LINK_SERIAL, 0x100u);
    for (uint32_t u = UART0; u <= UART1; u += 0x1000u) {
        UART_IBRD(u) = 1u;                    /* the baud rate means nothing to QEMU */
        UART_FBRD(u) = 0u;
        UART_LCRH(u) = UART_LCRH_FEN | UART_LCRH_8BIT;
        UART_CR(u) = UART_CR_EN;
    }
    UART_IMSC(UART0) = UART_INT_RX;
    nvic_enable(IRQ_UART0, 0x80);             /* below the sample clock (SysTick: 0) */
    log_str("amb boot fs=");
    log_kv("hz", AMB_FS);
    log_str("\n");
    SYST_RVR = SYSCLK / AMB_FS - 1u;
    SYST_CVR = 0;
    SYST_CSR = 7u;                            /* processor clock, interrupt, enable */
    static amb_cmd_t cmd;
    uint32_t next_report = 0;
    for (;;) {
        amb_fw_take_serial(&fw, &cmd, apply_timed);
#if AMB_SELFTEST
        static uint32_t answered = 0xFFFFFFFFu;
        if (fw.started && fw.n != answered) {
            answered = fw.n;
            selftest_command(answered);
            continue;                         /* parse it now */
        }
#endif
        while (!ring_empty(&tx) && !(UART_FR(UART0) & UART_FR_TXFF))
            UART_DR(UART0) = ring_take(&tx);
        uint32_t t_ms = ticks * 1000u / AMB_FS;
        if (t_ms >= next_report) {
            report(t_ms);
            next_report = t_ms + 250u;
        }
        irq_off();                            /* sleep unless a byte or a frame is waiting */
        if (ring_empty(&rx) && ring_empty(&tx))
            __asm volatile("wfi");
        irq_on();
    }
}

/* --- vector table ---------------------------------------------------------------------------- */
extern uint32_t _estack;
void Reset_Handler(void);
void Default_Handler(void);
void UART0_IRQHandler(void);
typedef void (*vector_t)(void);
#pragma GCC diagnostic ignored "-Woverride-init"
__attribute__((section(".vectors"), used)) static const vector_t vectors[16 + 32] = {
    [0] = (vector_t)(uintptr_t)&_estack,
    [1] = Reset_Handler,
    [2 ... 47] = Default_Handler,
    [15] = SysTick_Handler,
    [16 + IRQ_UART0] = UART0_IRQHandler,
};

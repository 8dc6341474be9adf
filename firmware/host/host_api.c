/* host_api.c - the flat accessors hil_sim/cboard.py (ctypes) needs beside the core's own
 * functions: struct sizes and the watchdog's state as two arrays (no struct mirroring in
 * Python, so the layout may change freely). */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stddef.h>
#include <time.h>

#include "amb_board.h"
#include "amb_fw.h"
#include "amb_wire.h"
#include <string.h>

size_t amb_host_sizeof(int which)
{
    switch (which) {
    case 0: return sizeof(amb_wd_t);
    case 1: return sizeof(amb_parser_t);
    case 2: return sizeof(amb_cmd_t);
    case 3: return sizeof(amb_fw_t);
    case 4: return sizeof(amb_sample_t);
    default: return 0;
    }
}

/* ints: armed, tripped, fading, trips, trip_fades, fresh, bridged, unbridged, extrapolated,
 * timeout_ns, last_feed_ns, cmd_seq (-1: unknown), lead, pflags, fade_n, fade_k, trip_time_ns
 * floats: out[4], corr[4], rot, v[4] */
#define WD_NINT 17
#define WD_NFLT 13
void amb_host_wd_state(const amb_wd_t *wd, int64_t *i, float *f)
{
    i[0] = wd->armed; i[1] = wd->tripped; i[2] = wd->fading;
    i[3] = wd->trips; i[4] = wd->trip_fades;
    i[5] = wd->periods_fresh; i[6] = wd->periods_bridged; i[7] = wd->periods_unbridged;
    i[8] = wd->extrapolated;
    i[9] = wd->timeout_ns; i[10] = wd->last_feed_ns;
    i[11] = wd->seq_known ? (int64_t)wd->cmd_seq : -1;
    i[12] = wd->lead; i[13] = wd->pflags; i[14] = wd->fade_n; i[15] = wd->fade_k;
    i[16] = wd->trip_time_ns;
    for (int a = 0; a < 4; a++) {
        f[a] = wd->out[a];
        f[4 + a] = wd->corr[a];
        f[9 + a] = wd->v[a];
    }
    f[8] = wd->rot;
}

void amb_host_wd_set_last_feed(amb_wd_t *wd, int64_t ns) { wd->last_feed_ns = ns; }

/* The parser's counters and fill: bytes_in, bytes_skipped, head, tail. */
void amb_host_parser_state(const amb_parser_t *p, int64_t *i)
{
    i[0] = (int64_t)p->bytes_in; i[1] = (int64_t)p->bytes_skipped;
    i[2] = p->head; i[3] = p->tail;
}

/* A sample from doubles (the test's values; float32 on the board). */
size_t amb_host_encode_sample(uint8_t *out, uint32_t seq, uint64_t t_ns, const float *vals9,
                              float edge_age, uint16_t edges, uint16_t flags, int sync)
{
    amb_sample_t s;
    s.seq = seq;
    s.t_ns = t_ns;
    for (int a = 0; a < 4; a++) {
        s.sensor[a] = vals9[a];
        s.control[a] = vals9[4 + a];
    }
    s.tach = vals9[8];
    s.edge_age = edge_age;
    s.edges = edges;
    s.flags = flags;
    return amb_encode_sample(out, &s, sync);
}

/* The firmware's health counters as an array (see amb_health_t, in order). */
void amb_host_fw_health(const amb_fw_t *fw, uint32_t *out)
{
    const amb_health_t *h = &fw->health;
    out[0] = h->samples_made; out[1] = h->samples_sent; out[2] = h->fifo_overflow;
    out[3] = h->cmds_ok; out[4] = h->cmds_applied; out[5] = h->cmds_unarmed;
    out[6] = h->cmds_stale; out[7] = h->arms; out[8] = h->disarms;
    for (int k = 0; k < AMB_N_STATUS; k++)
        out[9 + k] = h->cmds_bad[k];
    out[9 + AMB_N_STATUS] = h->late_periods;
}

/* drivers.protocol's float64[26] command record -> the core's command (lossless for a record
 * decoded from a frame: corr and rot are float32 values, the look-ahead multiples of 0.5 mV). */
void amb_host_cmd_from_rec(const double *rec, amb_cmd_t *cmd)
{
    cmd->seq = (uint32_t)rec[0];
    for (int a = 0; a < 4; a++)
        cmd->corr[a] = (float)rec[1 + a];
    cmd->flags = (uint8_t)rec[5];
    cmd->wd_us = (uint16_t)rec[6];
    cmd->version = (uint8_t)rec[7];
    for (int i = 0; i < AMB_N_AHEAD; i++) {
        double v = rec[8 + i];
        cmd->ahead[i] = v != v ? (int16_t)AMB_AHEAD_NONE : (int16_t)lrint(v * 2000.0);
    }
    cmd->rot = (float)rec[24];
    cmd->lead = (uint16_t)rec[25];
}

/* The core's cost per sample on this host (bench/bench_firmware.py): n periods of check +
 * output_for, a command answering most of them (every 10th late, a stall of 200 periods every
 * 5,000 with the re-arm after it); returns the elapsed ns (CLOCK_MONOTONIC). */
int64_t amb_host_bench_core(uint32_t n, float fs)
{
    static amb_wd_t wd;
    amb_wd_init(&wd, AMB_WATCHDOG_DEFAULT_NS, (int32_t)(0.020f * fs + 0.5f));
    amb_cmd_t c;
    memset(&c, 0, sizeof c);
    c.version = 3;
    c.lead = 1;
    c.rot = 0.809017f;
    for (int i = 0; i < AMB_N_AHEAD; i++)
        c.ahead[i] = (int16_t)(100 * i - 700);
    int64_t period = (int64_t)(1e9f / fs);
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    volatile float sink = 0.0f;
    for (uint32_t k = 0; k < n; k++) {
        int64_t now = (int64_t)k * period;
        amb_wd_check(&wd, now);
        const float *o = amb_wd_output_for(&wd, k);
        sink += o[0];
        uint32_t phase = k % 5000u;
        if (phase >= 4800u || k % 10u == 9u)
            continue;                       /* late, or the PC stalled */
        c.seq = k;
        c.flags = phase == 0 ? AMB_CMD_ARM : 0;
        c.corr[0] = (float)(k & 63u) * 0.01f;
        amb_wd_command(&wd, &c, now + period / 2);
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    (void)sink;
    return (int64_t)(t1.tv_sec - t0.tv_sec) * 1000000000ll + (t1.tv_nsec - t0.tv_nsec);
}

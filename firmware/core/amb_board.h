/* amb_board.h - the board's end of the watchdog contract: the prediction queue keyed by sample
 * index, the 1x continuation, the trip fade, ARM/DISARM, and the sample FIFO
 * (docs/protocol.md "The board watchdog", "Look-ahead").  The reference model is
 * drivers.protocol.BoardWatchdog; this is the same state machine in float32, call for call
 * (tests/unit/firmware/test_firmware_sequences.py runs both on the same sequences).  No heap: every table is inside
 * the structs, sized at compile time. */
#ifndef AMB_BOARD_H
#define AMB_BOARD_H

#include <stdint.h>

#include "amb_wire.h"

#define AMB_QLEN 256u                       /* prediction queue, periods (a power of two) */
#define AMB_WATCHDOG_DEFAULT_NS 50000000ll  /* 50 ms when an ARM carries wd_us = 0 */
#define AMB_EXTRAP_MAX_STEPS 65536u         /* a longer jump of n restarts the continuation */

typedef struct {
    int64_t default_timeout_ns, timeout_ns;
    int64_t last_feed_ns, trip_time_ns;
    int32_t fade_n;                         /* trip fade length in periods (0: cut at once) */
    int32_t fade_k;                         /* periods of the fade done */
    uint8_t armed, tripped, fading;
    uint8_t seq_known;                      /* a command has set cmd_seq */
    uint8_t have_n;                         /* a period has been evaluated (n valid) */
    uint8_t cls, ext;                       /* how period n was counted (0: not), extrapolated */
    uint16_t pflags;                        /* BRIDGED / UNBRIDGED of period n */
    uint16_t lead;                          /* the newest command's lead (0: rows dropped) */
    uint32_t cmd_seq;                       /* the sample the newest command answers */
    uint32_t n;                             /* the period evaluated last */
    float out[AMB_N_AXES];                  /* the correction applied (after the fade ramp) */
    float corr[AMB_N_AXES];                 /* the newest valid command's corr ... */
    float rot;                              /* ... and its rot (NaN = unknown) */
    float v[AMB_N_AXES], v1[AMB_N_AXES], v2[AMB_N_AXES];   /* before the ramp: n, n-1, n-2 */
    uint32_t qkey[AMB_QLEN];
    uint8_t qused[AMB_QLEN];
    int16_t qval[AMB_QLEN][AMB_N_AXES];     /* raw 0.5 mV, AMB_AHEAD_NONE = no value */
    /* counters */
    uint32_t trips, trip_fades;
    uint32_t periods_fresh, periods_bridged, periods_unbridged, extrapolated;
} amb_wd_t;

/* default_timeout_ns > 0; fade_n = round(fade_s * fs) periods. */
void amb_wd_init(amb_wd_t *wd, int64_t default_timeout_ns, int32_t fade_n);
/* One valid command received at now_ns (board clock). */
void amb_wd_command(amb_wd_t *wd, const amb_cmd_t *cmd, int64_t now_ns);
/* Trip if armed and starved past the timeout; 1 when it tripped on this call. */
int amb_wd_check(amb_wd_t *wd, int64_t now_ns);
/* The correction over the period that starts at sample n (wd->out, also returned). */
const float *amb_wd_output_for(amb_wd_t *wd, uint32_t n);
/* ARMED / TRIPPED now, BRIDGED / UNBRIDGED of the period evaluated last. */
uint16_t amb_wd_flags(const amb_wd_t *wd);
/* The queue's raw value for period n, axis a (AMB_AHEAD_NONE: none). */
int16_t amb_wd_queued(const amb_wd_t *wd, uint32_t n, int axis);

/* The sample FIFO (the UART / CAN transmit queue): full -> the oldest is dropped. */
#ifndef AMB_FIFO_LEN
#define AMB_FIFO_LEN 32u
#endif
typedef struct {
    amb_sample_t s[AMB_FIFO_LEN];
    uint32_t head, count, overflow, high_water;
} amb_fifo_t;

void amb_fifo_init(amb_fifo_t *f);
int amb_fifo_push(amb_fifo_t *f, const amb_sample_t *s);   /* 0 when the oldest was dropped */
const amb_sample_t *amb_fifo_oldest(const amb_fifo_t *f);  /* NULL when empty */
void amb_fifo_drop(amb_fifo_t *f);

#endif

/* amb_board.c - watchdog, prediction queue, continuation, trip fade; sample FIFO.
 * The same state machine as drivers.protocol.BoardWatchdog (read that docstring for the rules);
 * here in float32, with the same order of operations. */
#include "amb_board.h"

#include <string.h>

#define QMASK (AMB_QLEN - 1u)
enum { CLS_NONE = 0, CLS_FRESH = 1, CLS_BRIDGED = 2, CLS_UNBRIDGED = 3 };

static void zero4(float *x) { x[0] = x[1] = x[2] = x[3] = 0.0f; }
static void copy4(float *d, const float *s) { d[0] = s[0]; d[1] = s[1]; d[2] = s[2]; d[3] = s[3]; }

static void clear_queue(amb_wd_t *wd) { memset(wd->qused, 0, sizeof wd->qused); }

void amb_wd_init(amb_wd_t *wd, int64_t default_timeout_ns, int32_t fade_n)
{
    memset(wd, 0, sizeof *wd);
    wd->default_timeout_ns = wd->timeout_ns = default_timeout_ns;
    wd->fade_n = fade_n > 0 ? fade_n : 0;
    wd->rot = AMB_NANF;
    wd->lead = 1;
    wd->trip_time_ns = -1;
}

/* The queue slot for sample index i (claimed for it, emptied if it held another index), or -1
 * when i is before the period evaluated last or more than QLEN after it. */
static int slot_for(amb_wd_t *wd, uint32_t i)
{
    if (wd->have_n && (uint32_t)(i - wd->n) > AMB_QLEN)
        return -1;
    uint32_t q = i & QMASK;
    if (!wd->qused[q] || wd->qkey[q] != i) {
        wd->qused[q] = 1;
        wd->qkey[q] = i;
        for (int a = 0; a < AMB_N_AXES; a++)
            wd->qval[q][a] = (int16_t)AMB_AHEAD_NONE;
    }
    return (int)q;
}

void amb_wd_command(amb_wd_t *wd, const amb_cmd_t *cmd, int64_t now_ns)
{
    if (cmd->flags & AMB_CMD_DISARM) {
        wd->armed = wd->tripped = wd->fading = 0;
        zero4(wd->out);
        clear_queue(wd);
        wd->pflags = 0;
        return;
    }
    if (cmd->flags & AMB_CMD_ARM) {
        if (wd->fading) {   /* re-armed mid-fade: continue from the level the fade reached */
            float g = (float)(wd->fade_n - wd->fade_k) / (float)wd->fade_n;
            for (int a = 0; a < AMB_N_AXES; a++) {
                wd->v[a] *= g;
                wd->v1[a] *= g;
                wd->v2[a] *= g;
            }
        }
        wd->armed = 1;
        wd->tripped = wd->fading = 0;
        wd->timeout_ns = cmd->wd_us ? (int64_t)cmd->wd_us * 1000 : wd->default_timeout_ns;
        clear_queue(wd);
        wd->pflags = 0;
    }
    if (!wd->armed)
        return;
    wd->last_feed_ns = now_ns;
    copy4(wd->corr, cmd->corr);
    copy4(wd->out, cmd->corr);
    wd->cmd_seq = cmd->seq;
    wd->seq_known = 1;
    if (cmd->rot >= -1.0f && cmd->rot <= 1.0f)
        wd->rot = cmd->rot;
    else if (!(cmd->flags & AMB_CMD_ARM))   /* an ARM without a rot keeps the board's */
        wd->rot = AMB_NANF;
    wd->lead = (cmd->lead >= 1 && cmd->lead <= AMB_MAX_LEAD) ? cmd->lead : 0;
    if (!wd->lead)
        return;
    /* every row claims its slot, also a version-1 command's (all "none"), as the model does */
    for (uint32_t j = 0; j < AMB_AHEAD; j++) {
        int q = slot_for(wd, cmd->seq + wd->lead + j);
        if (q < 0)
            continue;
        for (int a = 0; a < AMB_N_AXES; a++) {
            int16_t r = cmd->ahead[j * AMB_N_AXES + a];
            if (r != AMB_AHEAD_NONE)
                wd->qval[q][a] = r;               /* newest wins */
        }
    }
}

int amb_wd_check(amb_wd_t *wd, int64_t now_ns)
{
    if (wd->armed && now_ns - wd->last_feed_ns > wd->timeout_ns) {
        wd->armed = 0;
        wd->tripped = 1;
        wd->trips++;
        wd->trip_time_ns = now_ns;
        if (wd->fade_n > 0) {
            wd->fading = 1;
            wd->fade_k = 0;
            wd->trip_fades++;
        } else {
            zero4(wd->out);
        }
        return 1;
    }
    return 0;
}

static void count(amb_wd_t *wd, uint8_t cls, uint8_t ext, int32_t k)
{
    if (cls == CLS_FRESH)
        wd->periods_fresh += (uint32_t)k;
    else if (cls == CLS_BRIDGED)
        wd->periods_bridged += (uint32_t)k;
    else {
        wd->periods_unbridged += (uint32_t)k;
        if (ext)
            wd->extrapolated += (uint32_t)k;
    }
}

static void period(amb_wd_t *wd, uint32_t n, int advance)
{
    if (advance) {
        copy4(wd->v2, wd->v1);
        copy4(wd->v1, wd->v);
        wd->n = n;
        wd->have_n = 1;
        wd->cls = CLS_NONE;
        wd->ext = 0;
    } else if (wd->cls) {                           /* re-evaluation: undo the period's count */
        count(wd, wd->cls, wd->ext, -1);
        wd->cls = CLS_NONE;
        wd->ext = 0;
    }
    float *v = wd->v, *o = wd->out;
    if (!wd->armed && !wd->fading) {
        zero4(v);
        zero4(o);
        wd->pflags = 0;
        return;
    }
    uint32_t d = wd->seq_known ? (uint32_t)(n - wd->cmd_seq) : 0u;
    uint8_t cls, ext = 0;
    if (d == 0 || d >= 0x80000000u) {               /* answered (or the command is ahead) */
        copy4(v, wd->corr);
        cls = CLS_FRESH;
    } else {
        uint32_t q = n & QMASK;
        int hit = wd->qused[q] && wd->qkey[q] == n;
        float rot = wd->rot;
        int cont = 0;
        for (int a = 0; a < AMB_N_AXES; a++) {
            int16_t r = hit ? wd->qval[q][a] : (int16_t)AMB_AHEAD_NONE;
            float x;
            if (r != AMB_AHEAD_NONE) {
                x = (float)r / 2000.0f;             /* 0.5 mV, correctly rounded */
            } else {                                /* nothing queued: the continuation */
                cont = 1;
                if (rot == rot) {
                    x = 2.0f * rot * wd->v1[a] - wd->v2[a];
                    if (x > AMB_COMMAND_VOLT_LIMIT)
                        x = AMB_COMMAND_VOLT_LIMIT;
                    else if (x < -AMB_COMMAND_VOLT_LIMIT)
                        x = -AMB_COMMAND_VOLT_LIMIT;
                    ext = 1;
                } else {
                    x = wd->v1[a];
                }
            }
            v[a] = x;
        }
        cls = cont ? CLS_UNBRIDGED : CLS_BRIDGED;
    }
    copy4(o, v);
    if (wd->armed) {
        wd->pflags = cls == CLS_FRESH ? 0 : cls == CLS_BRIDGED ? AMB_FLAG_BRIDGED : AMB_FLAG_UNBRIDGED;
        ext = (uint8_t)(ext && cls == CLS_UNBRIDGED);
        count(wd, cls, ext, 1);
        wd->cls = cls;
        wd->ext = ext;
        return;
    }
    /* fading after a trip (no counters: the board is not armed) */
    wd->pflags = AMB_FLAG_UNBRIDGED;
    if (advance)
        wd->fade_k++;
    int32_t m = wd->fade_n - wd->fade_k;
    if (m <= 0) {
        wd->fading = 0;
        zero4(o);
    } else {
        float g = (float)m / (float)wd->fade_n;
        for (int a = 0; a < AMB_N_AXES; a++)
            o[a] *= g;
    }
}

const float *amb_wd_output_for(amb_wd_t *wd, uint32_t n)
{
    if (wd->have_n && n == wd->n) {
        period(wd, n, 0);
    } else {
        if (wd->have_n) {
            uint32_t d = n - wd->n;
            if (d > 1u && d <= AMB_EXTRAP_MAX_STEPS)   /* periods the caller skipped */
                for (uint32_t m = wd->n + 1u; m != n; m++)
                    period(wd, m, 1);
        }
        period(wd, n, 1);
    }
    return wd->out;
}

uint16_t amb_wd_flags(const amb_wd_t *wd)
{
    return (uint16_t)((wd->armed ? AMB_FLAG_ARMED : 0) | (wd->tripped ? AMB_FLAG_TRIPPED : 0)
                      | wd->pflags);
}

int16_t amb_wd_queued(const amb_wd_t *wd, uint32_t n, int axis)
{
    uint32_t q = n & QMASK;
    if (!wd->qused[q] || wd->qkey[q] != n || axis < 0 || axis >= AMB_N_AXES)
        return (int16_t)AMB_AHEAD_NONE;
    return wd->qval[q][axis];
}

/* --- sample FIFO ----------------------------------------------------------------------------- */
void amb_fifo_init(amb_fifo_t *f) { memset(f, 0, sizeof *f); }

void amb_fifo_drop(amb_fifo_t *f)
{
    if (f->count) {
        f->head = (f->head + 1u) % AMB_FIFO_LEN;
        f->count--;
    }
}

int amb_fifo_push(amb_fifo_t *f, const amb_sample_t *s)
{
    int ok = 1;
    if (f->count >= AMB_FIFO_LEN) {
        f->overflow++;
        amb_fifo_drop(f);
        ok = 0;
    }
    f->s[(f->head + f->count) % AMB_FIFO_LEN] = *s;
    f->count++;
    if (f->count > f->high_water)
        f->high_water = f->count;
    return ok;
}

const amb_sample_t *amb_fifo_oldest(const amb_fifo_t *f)
{
    return f->count ? &f->s[f->head] : 0;
}

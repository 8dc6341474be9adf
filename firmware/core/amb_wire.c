/* amb_wire.c - frame encode/decode, CRC-16/CCITT-FALSE and the command stream parser.
 * Mirrors drivers/protocol/ (the reference: codec.py, stream.py) rule for rule; see amb_wire.h. */
#include "amb_wire.h"

#include <string.h>

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor (check 0x29B1).
 * The table from the polynomial at compile time; each shift names its operand twice (the
 * conditional form named it three times: 3^8 copies per entry, 111 MB after the preprocessor
 * and ~15 s of every compile of this file; 2^8 now). */
static const uint16_t crc_table[256] = {
#define C1(c) ((uint16_t)((((c) << 1) ^ ((((c) >> 15) & 1u) * 0x1021u)) & 0xFFFFu))
#define C2(c) C1(C1(c) & 0xFFFFu)
#define C4(c) C2(C2(c) & 0xFFFFu)
#define C8(c) ((uint16_t)(C4(C4(c) & 0xFFFFu) & 0xFFFFu))
#define R(b) C8((uint32_t)(b) << 8)
#define R4(b) R(b), R(b + 1), R(b + 2), R(b + 3)
#define R16(b) R4(b), R4(b + 4), R4(b + 8), R4(b + 12)
#define R64(b) R16(b), R16(b + 16), R16(b + 32), R16(b + 48)
    R64(0), R64(64), R64(128), R64(192)
#undef R64
#undef R16
#undef R4
#undef R
#undef C8
#undef C4
#undef C2
#undef C1
};

uint16_t amb_crc16(const uint8_t *p, size_t n)
{
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < n; i++)
        crc = (uint16_t)((crc << 8) ^ crc_table[((crc >> 8) ^ p[i]) & 0xFFu]);
    return crc;
}

/* --- little-endian access ------------------------------------------------------------------ */
static uint16_t rd16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t rd32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static float rdf(const uint8_t *p)
{
    uint32_t u = rd32(p);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}
static void wr16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void wr32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static void wrf(uint8_t *p, float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    wr32(p, u);
}

/* --- sample frame ---------------------------------------------------------------------------- */
size_t amb_encode_sample(uint8_t *out, const amb_sample_t *s, int sync)
{
    uint8_t *p = out;
    if (sync) { *p++ = 0xA5; *p++ = 0x5A; }
    uint8_t *c0 = p;
    *p++ = AMB_SAMPLE_VERSION;
    *p++ = AMB_TYPE_SAMPLE;
    wr32(p, s->seq); p += 4;
    wr32(p, (uint32_t)s->t_ns); wr32(p + 4, (uint32_t)(s->t_ns >> 32)); p += 8;
    for (int i = 0; i < AMB_N_AXES; i++) { wrf(p, s->sensor[i]); p += 4; }
    for (int i = 0; i < AMB_N_AXES; i++) { wrf(p, s->control[i]); p += 4; }
    wrf(p, s->tach); p += 4;
    wrf(p, s->edge_age); p += 4;
    wr16(p, s->edges); p += 2;
    wr16(p, s->flags); p += 2;
    wr16(p, amb_crc16(c0, (size_t)(p - c0))); p += 2;
    return (size_t)(p - out);
}

/* --- command frame --------------------------------------------------------------------------- */
/* d: the frame without its sync word; version already known good (1, 2 or 3), CRC checked. */
static int store_command(const uint8_t *d, amb_cmd_t *cmd)
{
    uint8_t version = d[0];
    float c[AMB_N_AXES];
    for (int i = 0; i < AMB_N_AXES; i++) {
        c[i] = rdf(d + 6 + 4 * i);
        if (!(c[i] >= -AMB_COMMAND_VOLT_LIMIT && c[i] <= AMB_COMMAND_VOLT_LIMIT))
            return AMB_BAD_VALUE;                       /* NaN fails too */
    }
    float rot = AMB_NANF;
    int full = version != 1;
    if (full) {
        rot = rdf(d + 58);
        if (rot == rot && !(rot >= -1.0f && rot <= 1.0f))
            return AMB_BAD_VALUE;
    }
    uint8_t hi = d[23];
    if (version == AMB_COMMAND_VERSION) {
        if (hi >= AMB_MAX_LEAD)
            return AMB_BAD_VALUE;
    } else if (hi) {
        return AMB_BAD_VALUE;
    }
    int16_t raw[AMB_N_AHEAD];
    for (int i = 0; i < AMB_N_AHEAD; i++) {
        raw[i] = full ? (int16_t)rd16(d + 26 + 2 * i) : (int16_t)AMB_AHEAD_NONE;
        if (raw[i] != AMB_AHEAD_NONE && (raw[i] > AMB_AHEAD_RAW_LIMIT || raw[i] < -AMB_AHEAD_RAW_LIMIT))
            return AMB_BAD_VALUE;
    }
    cmd->seq = rd32(d + 2);
    for (int i = 0; i < AMB_N_AXES; i++)
        cmd->corr[i] = c[i];
    cmd->flags = d[22];
    cmd->lead = (uint16_t)(hi + 1u);
    cmd->wd_us = rd16(d + 24);
    cmd->version = version;
    memcpy(cmd->ahead, raw, sizeof raw);
    cmd->rot = rot;
    return AMB_OK;
}

static size_t command_len(uint8_t version)
{
    if (version == 3 || version == 2)
        return AMB_COMMAND_FRAME_LEN;
    if (version == 1)
        return AMB_COMMAND_V1_FRAME_LEN;
    return 0;
}

int amb_decode_command_serial(const uint8_t *buf, size_t avail, amb_cmd_t *cmd)
{
    if (avail < AMB_COMMAND_V1_FRAME_LEN)
        return AMB_BAD_LENGTH;
    if (buf[0] != 0xA5 || buf[1] != 0x5A)
        return AMB_BAD_SYNC;
    size_t n = command_len(buf[2]);
    if (!n)
        return AMB_BAD_VERSION;
    if (avail < n)
        return AMB_BAD_LENGTH;
    if (buf[3] != AMB_TYPE_COMMAND)
        return AMB_BAD_TYPE;
    if (amb_crc16(buf + 2, n - 4) != rd16(buf + n - 2))
        return AMB_BAD_CRC;
    return store_command(buf + 2, cmd);
}

int amb_decode_command_can(const uint8_t *data, size_t n, amb_cmd_t *cmd)
{
    if (n != AMB_CAN_COMMAND_DLEN && n != AMB_CAN_COMMAND_V1_DLEN)
        return AMB_BAD_LENGTH;
    uint8_t v = data[0];
    size_t m;
    if (v == 3 || v == 2) {
        if (n != AMB_CAN_COMMAND_DLEN)
            return AMB_BAD_LENGTH;
        m = AMB_COMMAND_FRAME_LEN - 4;
    } else if (v == 1) {
        if (n != AMB_CAN_COMMAND_V1_DLEN)
            return AMB_BAD_LENGTH;
        m = AMB_COMMAND_V1_FRAME_LEN - 4;
    } else {
        return AMB_BAD_VERSION;
    }
    if (data[1] != AMB_TYPE_COMMAND)
        return AMB_BAD_TYPE;
    if (amb_crc16(data, m) != rd16(data + m))
        return AMB_BAD_CRC;
    return store_command(data, cmd);
}

void amb_cmd_to_rec(const amb_cmd_t *cmd, double *rec)
{
    rec[0] = cmd->seq;
    for (int i = 0; i < AMB_N_AXES; i++)
        rec[1 + i] = cmd->corr[i];
    rec[5] = cmd->flags;
    rec[6] = cmd->wd_us;
    rec[7] = cmd->version;
    for (int i = 0; i < AMB_N_AHEAD; i++)
        rec[8 + i] = cmd->ahead[i] == AMB_AHEAD_NONE ? (double)AMB_NANF : cmd->ahead[i] * 0.0005;
    rec[24] = cmd->rot;
    rec[25] = cmd->lead;
}

/* --- stream parser --------------------------------------------------------------------------- */
#define FRAME_MAX AMB_COMMAND_FRAME_LEN
#if AMB_PARSER_CAP < 4 * FRAME_MAX
#error "AMB_PARSER_CAP must hold at least 4 frames"
#endif

void amb_parser_init(amb_parser_t *p)
{
    memset(p, 0, sizeof *p);
    p->fresh = 1;
}

void amb_parser_reset(amb_parser_t *p)
{
    p->base += p->tail;
    p->head = p->tail = 0;
    p->quiet_until = p->base;
    p->fresh = 1;
}

static void compact(amb_parser_t *p)
{
    uint32_t h = p->head, t = p->tail;
    if (h == 0)
        return;
    uint32_t n = t - h;
    if (n)
        memmove(p->buf, p->buf + h, n);
    p->base += h;
    p->head = 0;
    p->tail = n;
}

uint8_t *amb_parser_writable(amb_parser_t *p, size_t *room)
{
    if (AMB_PARSER_CAP - p->tail < AMB_PARSER_CAP / 2)
        compact(p);
    *room = AMB_PARSER_CAP - p->tail;
    return p->buf + p->tail;
}

void amb_parser_commit(amb_parser_t *p, size_t n)
{
    if (n > AMB_PARSER_CAP - p->tail)               /* never beyond the buffer */
        n = AMB_PARSER_CAP - p->tail;
    p->tail += (uint32_t)n;
    p->bytes_in += n;
}

size_t amb_parser_feed(amb_parser_t *p, const uint8_t *data, size_t n)
{
    if (AMB_PARSER_CAP - p->tail < n)
        compact(p);
    size_t room = AMB_PARSER_CAP - p->tail;
    size_t k = n <= room ? n : room;
    memcpy(p->buf + p->tail, data, k);
    p->tail += (uint32_t)k;
    p->bytes_in += n;
    p->bytes_skipped += n - k;
    return k;
}

static int reject(amb_parser_t *p, int code, uint32_t at, uint32_t length)
{
    p->head = at + 1;
    p->bytes_skipped += 1;
    uint64_t a = p->base + at;
    if (a < p->quiet_until)
        return AMB_SILENT;
    p->quiet_until = a + length;
    return code;
}

static int error_span(amb_parser_t *p, int code, uint32_t start, uint32_t n)
{
    p->bytes_skipped += n;
    if (p->fresh && n < FRAME_MAX)
        return AMB_SILENT;              /* joining a live stream: a cut frame is no error */
    uint64_t a = p->base + start;
    if (a + n <= p->quiet_until)
        return AMB_SILENT;
    p->quiet_until = a + n;
    return code;
}

static int32_t find_sync(const uint8_t *b, uint32_t h, uint32_t t)
{
    for (uint32_t i = h; i + 1 < t; i++)
        if (b[i] == 0xA5 && b[i + 1] == 0x5A)
            return (int32_t)i;
    return -1;
}

int amb_parser_next(amb_parser_t *p, amb_cmd_t *cmd)
{
    const uint8_t *b = p->buf;
    for (;;) {
        uint32_t h = p->head, t = p->tail;
        int st;
        if (t - h < 2)
            return AMB_NEED_MORE;
        int32_t f = find_sync(b, h, t);
        if (f < 0) {
            uint32_t keep = b[t - 1] == 0xA5 ? 1u : 0u;
            uint32_t end = t - keep;
            if (end > h) {
                st = error_span(p, AMB_BAD_SYNC, h, end - h);
                p->head = end;
                if (st != AMB_SILENT)
                    return st;
            }
            return AMB_NEED_MORE;
        }
        uint32_t at = (uint32_t)f;
        if (at > h) {
            st = error_span(p, AMB_BAD_SYNC, h, at - h);
            p->head = at;
            if (st != AMB_SILENT)
                return st;
            continue;
        }
        if (t - at < 4)
            return AMB_NEED_MORE;
        uint32_t L = (uint32_t)command_len(b[at + 2]);
        if (!L) {
            st = reject(p, AMB_BAD_VERSION, at, FRAME_MAX);
            if (st != AMB_SILENT)
                return st;
            continue;
        }
        if (b[at + 3] != AMB_TYPE_COMMAND) {
            st = reject(p, AMB_BAD_TYPE, at, L);
        } else if (t - at < L) {
            return AMB_NEED_MORE;
        } else if (amb_crc16(b + at + 2, L - 4) != rd16(b + at + L - 2)) {
            st = reject(p, AMB_BAD_CRC, at, L);
        } else {
            p->head = at + L;
            p->quiet_until = p->base + at + L;
            p->fresh = 0;
            return store_command(b + at + 2, cmd);
        }
        if (st != AMB_SILENT)
            return st;
    }
}

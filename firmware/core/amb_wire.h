/* amb_wire.h - the ambalance wire protocol, board side (docs/protocol.md).
 *
 * Frames are little-endian and fixed size; this file packs and unpacks them byte by byte (no
 * struct overlay, no unaligned access), so it is endian- and alignment-independent.  The
 * executable reference is drivers/protocol/ (codec.py, stream.py); tests/unit/firmware/test_firmware_codec.py checks that both agree.
 * No heap, no OS, no floating point beyond float32 (the decoded record for the host is double).
 */
#ifndef AMB_WIRE_H
#define AMB_WIRE_H

#include <stddef.h>
#include <stdint.h>

#define AMB_N_AXES 4
#define AMB_AHEAD 4                             /* look-ahead rows per command */
#define AMB_N_AHEAD (AMB_AHEAD * AMB_N_AXES)    /* 16 int16 values */

#define AMB_SAMPLE_VERSION 1
#define AMB_COMMAND_VERSION 3
#define AMB_TYPE_SAMPLE 0x53
#define AMB_TYPE_COMMAND 0x43

#define AMB_SAMPLE_FRAME_LEN 62                 /* serial, with the sync word */
#define AMB_COMMAND_FRAME_LEN 66                /* versions 3 and 2 */
#define AMB_COMMAND_V1_FRAME_LEN 30
#define AMB_CAN_SAMPLE_DLEN 64
#define AMB_CAN_COMMAND_DLEN 64
#define AMB_CAN_COMMAND_V1_DLEN 32

#define AMB_CMD_ARM 0x01
#define AMB_CMD_DISARM 0x02
#define AMB_MAX_LEAD 252
#define AMB_AHEAD_NONE (-32768)
#define AMB_AHEAD_RAW_LIMIT 20000
#define AMB_COMMAND_VOLT_LIMIT 10.0f
#define AMB_NANF (__builtin_nanf(""))   /* no libm: the core needs only the compiler */

/* decode status, the same numbers as drivers.protocol */
enum {
    AMB_OK = 0, AMB_NEED_MORE = 1, AMB_BAD_SYNC = 2, AMB_BAD_VERSION = 3, AMB_BAD_TYPE = 4,
    AMB_BAD_CRC = 5, AMB_BAD_VALUE = 6, AMB_BAD_LENGTH = 7, AMB_SILENT = 8
};
#define AMB_N_STATUS 9

/* sample flags (u16) */
#define AMB_FLAG_ARMED 0x0001
#define AMB_FLAG_TRIPPED 0x0002
#define AMB_FLAG_BRIDGED 0x0004
#define AMB_FLAG_UNBRIDGED 0x0008

typedef struct {
    uint32_t seq;
    uint64_t t_ns;
    float sensor[AMB_N_AXES];
    float control[AMB_N_AXES];
    float tach;
    float edge_age;                 /* NaN: edges not time-stamped */
    uint16_t edges;
    uint16_t flags;
} amb_sample_t;

typedef struct {
    uint32_t seq;
    float corr[AMB_N_AXES];
    uint8_t flags;                  /* ARM / DISARM */
    uint8_t version;                /* 1, 2, 3 */
    uint16_t lead;                  /* 1 .. 252 (versions 1 and 2: 1) */
    uint16_t wd_us;
    int16_t ahead[AMB_N_AHEAD];     /* row-major [row][axis], AMB_AHEAD_NONE = no prediction */
    float rot;                      /* NaN = unknown (always NaN in version 1) */
} amb_cmd_t;

uint16_t amb_crc16(const uint8_t *p, size_t n);

/* Sample frame: serial (62 bytes, sync) or CAN FD data field (60 bytes, then pad to 64 by the
 * caller).  Returns bytes written. */
size_t amb_encode_sample(uint8_t *out, const amb_sample_t *s, int sync);

/* Command frames: a complete serial frame (sync first) or a CAN FD data field (n = its DLC
 * length).  *cmd is written only on AMB_OK. */
int amb_decode_command_serial(const uint8_t *buf, size_t avail, amb_cmd_t *cmd);
int amb_decode_command_can(const uint8_t *data, size_t n, amb_cmd_t *cmd);

/* The serial stream parser: finds, checks and decodes command frames in a byte stream,
 * resynchronising on the sync word; reports each damaged frame once (as
 * drivers.protocol.StreamParser does, status for status). */
#ifndef AMB_PARSER_CAP
#define AMB_PARSER_CAP 512
#endif
typedef struct {
    uint8_t buf[AMB_PARSER_CAP];
    uint32_t head, tail;            /* first unparsed byte, end of data */
    uint64_t base;                  /* stream offset of buf[0] */
    uint64_t quiet_until;           /* stream offset before which errors are not reported again */
    uint8_t fresh;                  /* no good frame since reset */
    uint64_t bytes_in, bytes_skipped;
} amb_parser_t;

void amb_parser_init(amb_parser_t *p);
void amb_parser_reset(amb_parser_t *p);
/* Free space at the end of the buffer (compacting when less than half is free). */
uint8_t *amb_parser_writable(amb_parser_t *p, size_t *room);
void amb_parser_commit(amb_parser_t *p, size_t n);
size_t amb_parser_feed(amb_parser_t *p, const uint8_t *data, size_t n);
int amb_parser_next(amb_parser_t *p, amb_cmd_t *cmd);

/* The decoded command as drivers.protocol's float64[26] record (host conformance tests). */
#define AMB_COMMAND_REC_LEN 26
void amb_cmd_to_rec(const amb_cmd_t *cmd, double *rec);

#endif

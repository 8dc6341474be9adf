/* fuzz_parser.c - runs the core's command parsers over a file of inputs (built with
 * -fsanitize=address,undefined: any memory error or undefined behaviour aborts the run) and
 * writes what they decoded, for tests/unit/firmware/test_firmware_fuzz.py to compare with drivers.protocol.
 *
 * input:  records  u8 kind | u32 len | len bytes
 *         kind 0: a serial command frame (amb_decode_command_serial over exactly len bytes)
 *         kind 1: a CAN FD data field (amb_decode_command_can)
 *         kind 2: a chunk of the serial stream (amb_parser_feed, then amb_parser_next until
 *                 AMB_NEED_MORE), kind 3: amb_parser_reset
 * output: per decode result  i32 status | 26 x f64 record (-777 everywhere unless AMB_OK)
 * usage:  fuzz_parser IN OUT */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "amb_wire.h"

static amb_parser_t parser;

static void emit(FILE *out, int st, const amb_cmd_t *cmd)
{
    double rec[AMB_COMMAND_REC_LEN];
    for (int i = 0; i < AMB_COMMAND_REC_LEN; i++)
        rec[i] = -777.0;
    if (st == AMB_OK)
        amb_cmd_to_rec(cmd, rec);
    int32_t s = st;
    if (fwrite(&s, sizeof s, 1, out) != 1 || fwrite(rec, sizeof rec, 1, out) != 1) {
        perror("fuzz_parser: write");
        exit(2);
    }
}

int main(int argc, char **argv)
{
    if (argc != 3) {
        fprintf(stderr, "usage: fuzz_parser IN OUT\n");
        return 2;
    }
    FILE *in = fopen(argv[1], "rb"), *out = fopen(argv[2], "wb");
    if (!in || !out) {
        perror("fuzz_parser: open");
        return 2;
    }
    amb_parser_init(&parser);
    unsigned long n_inputs = 0;
    for (;;) {
        uint8_t hdr[5];
        size_t got = fread(hdr, 1, sizeof hdr, in);
        if (got == 0)
            break;
        if (got != sizeof hdr) {
            fprintf(stderr, "fuzz_parser: truncated record header after %lu inputs\n", n_inputs);
            return 2;
        }
        uint32_t len = (uint32_t)hdr[1] | ((uint32_t)hdr[2] << 8) | ((uint32_t)hdr[3] << 16)
                       | ((uint32_t)hdr[4] << 24);
        /* an exact-size heap copy, so that ASan sees any read past the input's end */
        uint8_t *data = malloc(len ? len : 1);
        if (!data || fread(data, 1, len, in) != len) {
            fprintf(stderr, "fuzz_parser: truncated record %lu (%u bytes)\n", n_inputs, len);
            return 2;
        }
        amb_cmd_t cmd;
        memset(&cmd, 0, sizeof cmd);
        switch (hdr[0]) {
        case 0:
            emit(out, amb_decode_command_serial(data, len, &cmd), &cmd);
            break;
        case 1:
            emit(out, amb_decode_command_can(data, len, &cmd), &cmd);
            break;
        case 2: {
            size_t k = amb_parser_feed(&parser, data, len);
            (void)k;
            for (;;) {
                int st = amb_parser_next(&parser, &cmd);
                emit(out, st, &cmd);
                if (st == AMB_NEED_MORE)
                    break;
            }
            break;
        }
        case 3:
            amb_parser_reset(&parser);
            break;
        default:
            fprintf(stderr, "fuzz_parser: record %lu has kind %u, expected 0..3\n", n_inputs, hdr[0]);
            return 2;
        }
        free(data);
        n_inputs++;
    }
    fclose(out);
    fprintf(stderr, "fuzz_parser: %lu inputs\n", n_inputs);
    return 0;
}

/* amb_fw.h - the firmware around the core: what runs in the sample-clock interrupt and on
 * received bytes / CAN frames, the transmit queue and the health counters.  Calls the port's
 * HAL (amb_hal.h).  One amb_fw_t per board, statically allocated by the port. */
#ifndef AMB_FW_H
#define AMB_FW_H

#include <stdint.h>

#include "amb_board.h"
#include "amb_wire.h"

enum { AMB_LINK_SERIAL = 0, AMB_LINK_CAN = 1 };

typedef struct {
    uint32_t samples_made, samples_sent, fifo_overflow;
    uint32_t cmds_ok, cmds_applied, cmds_unarmed, cmds_stale, arms, disarms;
    uint32_t cmds_bad[AMB_N_STATUS];            /* by status code */
    uint32_t late_periods;                      /* bridged + unbridged (armed) */
} amb_health_t;

typedef struct {
    amb_wd_t wd;
    amb_parser_t parser;
    amb_fifo_t fifo;
    amb_health_t health;
    amb_cmd_t cmd;                              /* the command being decoded */
    uint32_t seq;                               /* the next sample's sequence number */
    uint32_t n;                                 /* the running period (newest sample sent) */
    uint8_t started;                            /* a sample has been made */
    uint8_t link;                               /* AMB_LINK_SERIAL / AMB_LINK_CAN */
    uint32_t can_id_base;
    int64_t period_ns;
    uint8_t frame[AMB_CAN_SAMPLE_DLEN];
} amb_fw_t;

void amb_fw_init(amb_fw_t *fw, float fs, int64_t default_timeout_ns, float fade_s, int link,
                 uint32_t can_id_base);
/* The sample-clock interrupt: watchdog check, make and queue the sample (flags of the period
 * that just ended), output for the period that starts now. */
void amb_fw_on_sample_clock(amb_fw_t *fw);
/* Received serial bytes (from the UART interrupt / DMA): every command is applied at once. */
void amb_fw_on_rx(amb_fw_t *fw, const uint8_t *p, size_t n);
/* What the main loop does with a command it took (amb_fw_apply at hal_now_ns, as the port
 * guards it against the sample interrupt). */
typedef void (*amb_fw_apply_fn)(amb_fw_t *fw, const amb_cmd_t *cmd);
/* The main loop's serial side: what hal_uart_read has, read straight into the parser; each
 * good command to apply(fw, cmd) in turn (decoded into *cmd, the main loop's own: fw->cmd
 * belongs to the interrupts), each bad one counted.  Returns the bytes read (0: none came). */
size_t amb_fw_take_serial(amb_fw_t *fw, amb_cmd_t *cmd, amb_fw_apply_fn apply);
/* A received CAN FD frame. */
void amb_fw_on_can(amb_fw_t *fw, uint32_t id, const uint8_t *data, size_t len);
/* Move queued samples to the link while it takes them (call from the main loop / TX IRQ). */
void amb_fw_pump_tx(amb_fw_t *fw);
/* One decoded command (from the parser or the CAN decoder) at now_ns. */
void amb_fw_apply(amb_fw_t *fw, const amb_cmd_t *cmd, int64_t now_ns);

#endif

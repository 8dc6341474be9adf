/* amb_fw.c - the firmware around the core (amb_fw.h): the board-side loop of docs/protocol.md
 * ("Board-side loop (sketch)"), on the port's HAL. */
#include "amb_fw.h"

#include <string.h>

#include "amb_hal.h"

void amb_fw_init(amb_fw_t *fw, float fs, int64_t default_timeout_ns, float fade_s, int link,
                 uint32_t can_id_base)
{
    memset(fw, 0, sizeof *fw);
    int32_t fade_n = (int32_t)(fade_s * fs + 0.5f);     /* fade_s, fs > 0 */
    amb_wd_init(&fw->wd, default_timeout_ns, fade_n);
    amb_parser_init(&fw->parser);
    amb_fifo_init(&fw->fifo);
    fw->link = (uint8_t)link;
    fw->can_id_base = can_id_base;
    fw->period_ns = (int64_t)(1e9f / fs + 0.5f);
}

static float edge_age_s(int64_t now, int64_t edge)
{
    if (edge < 0)
        return AMB_NANF;
    float a = (float)(now - edge) * 1e-9f;
    return a > 60.0f ? 60.0f : a < 0.0f ? 0.0f : a;   /* docs: saturate at 60 s */
}

void amb_fw_on_sample_clock(amb_fw_t *fw)
{
    int64_t now = hal_now_ns();
    amb_wd_t *wd = &fw->wd;
    amb_wd_check(wd, now);
    amb_sample_t s;
    hal_adc_read(s.sensor, s.control, &s.tach);
    int64_t edge;
    hal_tach_capture(&s.edges, &edge);
    s.edge_age = edge_age_s(now, edge);
    s.seq = fw->seq;
    s.t_ns = (uint64_t)now;
    s.flags = (uint16_t)(amb_wd_flags(wd) | (hal_pid_off_bits() & 0x00F0u));
    if (!amb_fifo_push(&fw->fifo, &s))
        fw->health.fifo_overflow++;
    fw->health.samples_made++;
    fw->n = fw->seq++;                      /* the newest sample: its period starts now */
    fw->started = 1;
    uint32_t late0 = wd->periods_bridged + wd->periods_unbridged;
    hal_dac_write(amb_wd_output_for(wd, fw->n));
    fw->health.late_periods += wd->periods_bridged + wd->periods_unbridged - late0;
}

void amb_fw_apply(amb_fw_t *fw, const amb_cmd_t *cmd, int64_t now_ns)
{
    amb_wd_t *wd = &fw->wd;
    amb_health_t *h = &fw->health;
    int disarm = (cmd->flags & AMB_CMD_DISARM) != 0;
    int live = wd->armed || (cmd->flags & AMB_CMD_ARM);
    h->cmds_ok++;
    if (cmd->flags & AMB_CMD_ARM)
        h->arms++;
    if (disarm)
        h->disarms++;
    else if (!live)
        h->cmds_unarmed++;                  /* no effect: only an ARM brings the outputs back */
    amb_wd_command(wd, cmd, now_ns);
    if (disarm) {
        hal_dac_write(wd->out);             /* 0 V at once */
        return;
    }
    if (!live)
        return;
    h->cmds_applied++;
    if (fw->started && cmd->seq != fw->n)
        h->cmds_stale++;                    /* applied all the same: the newest command wins */
    if (fw->started) {                      /* re-evaluate the running period (maybe fresh now) */
        uint32_t late0 = wd->periods_bridged + wd->periods_unbridged;
        hal_dac_write(amb_wd_output_for(wd, fw->n));
        h->late_periods += wd->periods_bridged + wd->periods_unbridged - late0;
    }
}

/* Every whole command the parser holds: the good ones to apply(), the bad ones counted. */
static void take_parsed(amb_fw_t *fw, amb_cmd_t *cmd, amb_fw_apply_fn apply)
{
    for (;;) {
        int st = amb_parser_next(&fw->parser, cmd);
        if (st == AMB_NEED_MORE)
            return;
        if (st == AMB_OK)
            apply(fw, cmd);
        else
            fw->health.cmds_bad[st]++;
    }
}

static void apply_now(amb_fw_t *fw, const amb_cmd_t *cmd)
{
    amb_fw_apply(fw, cmd, hal_now_ns());
}

void amb_fw_on_rx(amb_fw_t *fw, const uint8_t *p, size_t n)
{
    while (n) {
        size_t k = amb_parser_feed(&fw->parser, p, n);
        p += k;
        n -= k;
        take_parsed(fw, &fw->cmd, apply_now);
        if (!k)
            break;
    }
}

size_t amb_fw_take_serial(amb_fw_t *fw, amb_cmd_t *cmd, amb_fw_apply_fn apply)
{
    size_t room;
    uint8_t *w = amb_parser_writable(&fw->parser, &room);
    size_t n = hal_uart_read(w, room);
    amb_parser_commit(&fw->parser, n);
    take_parsed(fw, cmd, apply);
    return n;
}

void amb_fw_on_can(amb_fw_t *fw, uint32_t id, const uint8_t *data, size_t len)
{
    if (id != fw->can_id_base)
        return;
    int st = amb_decode_command_can(data, len, &fw->cmd);
    if (st == AMB_OK)
        amb_fw_apply(fw, &fw->cmd, hal_now_ns());
    else
        fw->health.cmds_bad[st]++;
}

void amb_fw_pump_tx(amb_fw_t *fw)
{
    const amb_sample_t *s;
    while ((s = amb_fifo_oldest(&fw->fifo)) != 0) {
        if (fw->link == AMB_LINK_SERIAL) {
            if (hal_uart_tx_room() < AMB_SAMPLE_FRAME_LEN)
                return;
            size_t n = amb_encode_sample(fw->frame, s, 1);
            hal_uart_write(fw->frame, n);
        } else {
            size_t n = amb_encode_sample(fw->frame, s, 0);
            memset(fw->frame + n, 0, AMB_CAN_SAMPLE_DLEN - n);
            if (!hal_can_send(fw->can_id_base + 1u, fw->frame, AMB_CAN_SAMPLE_DLEN))
                return;
        }
        amb_fifo_drop(&fw->fifo);
        fw->health.samples_sent++;
    }
}

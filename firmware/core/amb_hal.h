/* amb_hal.h - what a board port provides to the core (firmware/core/amb_fw.c).
 * One implementation per board: firmware/stm32g474/hal_stm32g474.c (the Nucleo),
 * firmware/qemu/main.c (the QEMU smoke test, lm3s6965evb), firmware/host/hal_host.c (the host
 * library).
 * docs/firmware.md, "Porting", says what each function must guarantee. */
#ifndef AMB_HAL_H
#define AMB_HAL_H

#include <stddef.h>
#include <stdint.h>

/* The board clock: ns since power-up, monotonic (a free-running timer; wraps after 584 years). */
int64_t hal_now_ns(void);

/* The 8 analog inputs latched at this sample-clock trigger, in volts at the BNC (after the
 * front end's scaling): sensor 1x, 1y, 2x, 2y; control 1x, 1y, 2x, 2y; and the tach level.
 * A channel the port cannot read is NaN. */
void hal_adc_read(float sensor[4], float control[4], float *tach);

/* The 4 correction outputs, volts at the BNC (the port clamps to its DAC range). */
void hal_dac_write(const float corr[4]);

/* Tach input capture: the running count of rising edges and the board time of the latest
 * (-1: none yet). */
void hal_tach_capture(uint16_t *edges, int64_t *last_edge_ns);

/* Analog PID switched off per axis (front-panel bits 4..7 of the sample flags), 0 if unknown. */
uint16_t hal_pid_off_bits(void);

/* Serial: non-blocking.  hal_uart_tx_room: bytes the transmit path takes now;
 * hal_uart_write: queue n <= room bytes; hal_uart_read: up to n received bytes, returns count. */
size_t hal_uart_tx_room(void);
void hal_uart_write(const uint8_t *p, size_t n);
size_t hal_uart_read(uint8_t *p, size_t n);

/* CAN FD: queue one frame (id 11-bit, len 64 or 32) for sending; 0 if the TX FIFO is full. */
int hal_can_send(uint32_t id, const uint8_t *data, size_t len);

#endif

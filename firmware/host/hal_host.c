/* hal_host.c - the HAL of the host build (libambcore.so): the "hardware" is a set of variables
 * the test sets and reads through ctypes (hil_sim/cboard.py).  Single-threaded. */
#include <string.h>

#include "amb_hal.h"

int64_t amb_host_now_ns;
float amb_host_adc[9];                      /* sensor x4, control x4, tach */
float amb_host_dac[4];
uint32_t amb_host_dac_writes;
uint16_t amb_host_edges;
int64_t amb_host_last_edge_ns = -1;
uint16_t amb_host_pid_off;
#define TX_CAP 8192
uint8_t amb_host_tx[TX_CAP];
size_t amb_host_tx_len;
size_t amb_host_tx_limit = TX_CAP;          /* the test can shrink the link's room */

int64_t hal_now_ns(void) { return amb_host_now_ns; }

void hal_adc_read(float sensor[4], float control[4], float *tach)
{
    memcpy(sensor, amb_host_adc, 4 * sizeof(float));
    memcpy(control, amb_host_adc + 4, 4 * sizeof(float));
    *tach = amb_host_adc[8];
}

void hal_dac_write(const float corr[4])
{
    memcpy(amb_host_dac, corr, sizeof amb_host_dac);
    amb_host_dac_writes++;
}

void hal_tach_capture(uint16_t *edges, int64_t *last_edge_ns)
{
    *edges = amb_host_edges;
    *last_edge_ns = amb_host_last_edge_ns;
}

uint16_t hal_pid_off_bits(void) { return amb_host_pid_off; }

size_t hal_uart_tx_room(void)
{
    return amb_host_tx_limit > amb_host_tx_len ? amb_host_tx_limit - amb_host_tx_len : 0;
}

void hal_uart_write(const uint8_t *p, size_t n)
{
    if (n > hal_uart_tx_room())
        n = hal_uart_tx_room();
    memcpy(amb_host_tx + amb_host_tx_len, p, n);
    amb_host_tx_len += n;
}

size_t hal_uart_read(uint8_t *p, size_t n) { (void)p; (void)n; return 0; }

int hal_can_send(uint32_t id, const uint8_t *data, size_t len)
{
    (void)id;
    if (len > hal_uart_tx_room())
        return 0;
    hal_uart_write(data, len);
    return 1;
}

/* uart_ring.h - the serial byte rings of the Cortex-M ports (qemu/main.c,
 * stm32g474/hal_stm32g474.c): one each way between the UART interrupt and the rest.  Transmit:
 * head moved by hal_uart_write (the sample interrupt), tail by whatever feeds the UART.
 * Receive: head moved by the UART's receive interrupt, tail by hal_uart_read (the main loop).
 * Each index has one writer, so no lock; the indices run free and are masked, so
 * AMB_UART_RING (bytes per ring, defined by the port before the include) is a power of two.
 * The port owns its rings (static amb_ring_t) and its UART registers; this is the ring
 * arithmetic both ports had written out. */
#ifndef UART_RING_H
#define UART_RING_H
#include <stddef.h>
#include <stdint.h>

#ifndef AMB_UART_RING
#error "define AMB_UART_RING (bytes per ring, a power of two) before including uart_ring.h"
#endif
_Static_assert((AMB_UART_RING & (AMB_UART_RING - 1u)) == 0, "AMB_UART_RING: a power of two");

typedef struct {
    volatile uint8_t buf[AMB_UART_RING];
    volatile uint32_t head, tail;
} amb_ring_t;

/* bytes that fit now */
static inline size_t ring_room(const amb_ring_t *r)
{
    return AMB_UART_RING - (r->head - r->tail);
}

static inline int ring_empty(const amb_ring_t *r) { return r->tail == r->head; }

/* the producer: byte b in; 0 when the ring is full (b is not kept) */
static inline int ring_put(amb_ring_t *r, uint8_t b)
{
    if (r->head - r->tail >= AMB_UART_RING)
        return 0;
    r->buf[r->head & (AMB_UART_RING - 1u)] = b;
    r->head++;
    return 1;
}

/* the producer: up to n bytes of p in, as many as fit */
static inline void ring_write(amb_ring_t *r, const uint8_t *p, size_t n)
{
    for (size_t i = 0; i < n && ring_put(r, p[i]); i++) {
    }
}

/* the consumer: the oldest byte (the ring must not be empty) */
static inline uint8_t ring_take(amb_ring_t *r)
{
    uint8_t b = r->buf[r->tail & (AMB_UART_RING - 1u)];
    r->tail++;
    return b;
}

/* the consumer: up to n bytes into p; returns how many */
static inline size_t ring_read(amb_ring_t *r, uint8_t *p, size_t n)
{
    size_t k = 0;
    while (k < n && !ring_empty(r))
        p[k++] = ring_take(r);
    return k;
}

#endif

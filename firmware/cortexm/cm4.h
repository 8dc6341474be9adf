/* cm4.h - the Cortex-M4 core registers the ports use (ARMv7-M ARM, B3): NVIC, SysTick. */
#ifndef CM4_H
#define CM4_H
#include <stdint.h>

#define REG32(a) (*(volatile uint32_t *)(a))
#define NVIC_ISER(n) REG32(0xE000E100u + 4u * (n))
#define NVIC_IPR8(irq) (*(volatile uint8_t *)(0xE000E400u + (irq)))
#define SYST_CSR REG32(0xE000E010u)
#define SYST_RVR REG32(0xE000E014u)
#define SYST_CVR REG32(0xE000E018u)

static inline void nvic_enable(unsigned irq, uint8_t prio)
{
    NVIC_IPR8(irq) = prio;
    NVIC_ISER(irq >> 5) = 1u << (irq & 31u);
}
static inline void irq_off(void) { __asm volatile("cpsid i" ::: "memory"); }
static inline void irq_on(void) { __asm volatile("cpsie i" ::: "memory"); }

#endif

/* main.c - the ambalance board firmware on the NUCLEO-G474RE (docs/firmware.md).
 *
 * Interrupts: TIM6 (the sample clock, fs) runs amb_fw_on_sample_clock - watchdog check, ADC,
 * sample into the FIFO, DAC for the new period - and moves the frame to the UART ring (or the
 * CAN Tx FIFO).  The UART interrupt only moves bytes; the main loop parses them and applies each
 * command with the sample clock masked (a few microseconds), so the core's state has one writer
 * at a time.  Build-time settings: AMB_FS (2000), AMB_BAUD (3000000), AMB_USE_CAN (0). */
#include <stdint.h>

#include "amb_fw.h"
#include "amb_hal.h"
#include "cm4.h"
#include "hal_stm32g474.h"
#include "regs.h"

#ifndef AMB_FS
#define AMB_FS 2000.0f
#endif
#ifndef AMB_BAUD
#define AMB_BAUD 3000000u
#endif
#ifndef AMB_USE_CAN
#define AMB_USE_CAN 0
#endif
#define AMB_CAN_ID_BASE 0x100u

static amb_fw_t fw;

void TIM6_DAC_IRQHandler(void)
{
    if (sample_clock_pending_clear()) {
        amb_fw_on_sample_clock(&fw);
        amb_fw_pump_tx(&fw);
    }
}

/* a command from the main loop, applied with the sample interrupt held off */
static void apply_locked(amb_fw_t *f, const amb_cmd_t *c)
{
    irq_off();
    amb_fw_apply(f, c, hal_now_ns());
    irq_on();
}

int main(void)
{
    amb_fw_init(&fw, AMB_FS, AMB_WATCHDOG_DEFAULT_NS, 0.020f,
                AMB_USE_CAN ? AMB_LINK_CAN : AMB_LINK_SERIAL, AMB_CAN_ID_BASE);
    board_init(&fw, AMB_FS, AMB_BAUD, AMB_USE_CAN, AMB_CAN_ID_BASE);
    static amb_cmd_t cmd;
    for (;;) {
        if (!amb_fw_take_serial(&fw, &cmd, apply_locked))
            __asm volatile("wfi");
    }
}

/* --- vector table (RM0440 table 97) --------------------------------------------------------- */
extern uint32_t _estack;
void Reset_Handler(void);
void Default_Handler(void);
void TIM2_IRQHandler(void);
void USART1_IRQHandler(void);
void FDCAN1_IT0_IRQHandler(void);

typedef void (*vector_t)(void);
/* every entry Default_Handler, then the ones this port uses (GNU range designators) */
#pragma GCC diagnostic ignored "-Woverride-init"
__attribute__((section(".vectors"), used)) static const vector_t vectors[16 + N_IRQ] = {
    [0] = (vector_t)(uintptr_t)&_estack,
    [1] = Reset_Handler,
    [2 ... 15] = Default_Handler,
    [16 ... 16 + N_IRQ - 1] = Default_Handler,
    [16 + IRQ_TIM2] = TIM2_IRQHandler,
    [16 + IRQ_USART1] = USART1_IRQHandler,
    [16 + IRQ_TIM6_DAC] = TIM6_DAC_IRQHandler,
    [16 + IRQ_FDCAN1_IT0] = FDCAN1_IT0_IRQHandler,
};

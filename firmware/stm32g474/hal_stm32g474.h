/* hal_stm32g474.h - bring-up of the NUCLEO-G474RE port (hal_stm32g474.c). */
#ifndef HAL_STM32G474_H
#define HAL_STM32G474_H
#include <stdint.h>

#include "amb_fw.h"

void board_init(amb_fw_t *fw, float fs, uint32_t baud, int use_can, uint32_t can_id_base);
int sample_clock_pending_clear(void);
extern volatile uint32_t hal_rx_overruns;

#endif

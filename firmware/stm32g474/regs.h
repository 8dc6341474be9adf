/* regs.h - the STM32G474 registers this port uses, from the reference manual RM0440 (rev 8):
 * addresses from the memory map (2.2.2), offsets and bits from each peripheral's register
 * chapter.  Only what hal_stm32g474.c touches. */
#ifndef STM32G474_REGS_H
#define STM32G474_REGS_H
#include "cm4.h"

/* RCC (7.4) */
#define RCC_BASE 0x40021000u
#define RCC_CR REG32(RCC_BASE + 0x00u)
#define RCC_CR_HSION (1u << 8)
#define RCC_CR_HSIRDY (1u << 10)
#define RCC_CR_PLLON (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_CFGR REG32(RCC_BASE + 0x08u)
#define RCC_CFGR_SW_PLL 3u
#define RCC_CFGR_SWS_MASK (3u << 2)
#define RCC_CFGR_SWS_PLL (3u << 2)
#define RCC_CFGR_HPRE_DIV2 (8u << 4)
#define RCC_PLLCFGR REG32(RCC_BASE + 0x0Cu)
#define RCC_PLLCFGR_SRC_HSI16 2u
#define RCC_PLLCFGR_M(m) (((m) - 1u) << 4)
#define RCC_PLLCFGR_N(n) ((n) << 8)
#define RCC_PLLCFGR_REN (1u << 24)
#define RCC_PLLCFGR_R_DIV2 (0u << 25)
#define RCC_AHB2ENR REG32(RCC_BASE + 0x4Cu)
#define RCC_AHB2ENR_GPIOA (1u << 0)
#define RCC_AHB2ENR_GPIOB (1u << 1)
#define RCC_AHB2ENR_GPIOC (1u << 2)
#define RCC_AHB2ENR_ADC12 (1u << 13)
#define RCC_AHB2ENR_DAC1 (1u << 16)
#define RCC_AHB2ENR_DAC2 (1u << 17)
#define RCC_AHB2ENR_DAC3 (1u << 18)
#define RCC_APB1ENR1 REG32(RCC_BASE + 0x58u)
#define RCC_APB1ENR1_TIM2 (1u << 0)
#define RCC_APB1ENR1_TIM6 (1u << 4)
#define RCC_APB1ENR1_FDCAN (1u << 25)
#define RCC_APB1ENR1_PWR (1u << 28)
#define RCC_APB2ENR REG32(RCC_BASE + 0x60u)
#define RCC_APB2ENR_SYSCFG (1u << 0)
#define RCC_APB2ENR_USART1 (1u << 14)
#define RCC_CCIPR REG32(RCC_BASE + 0x88u)
#define RCC_CCIPR_FDCAN_PCLK1 (2u << 24)
#define RCC_CCIPR_FDCAN_MASK (3u << 24)
#define RCC_CCIPR_ADC12_SYSCLK (2u << 28)
#define RCC_CCIPR_ADC12_MASK (3u << 28)

/* PWR (6.4): range 1 boost mode for 170 MHz */
#define PWR_CR5 REG32(0x40007000u + 0x80u)
#define PWR_CR5_R1MODE (1u << 8)

/* FLASH (3.7) */
#define FLASH_ACR REG32(0x40022000u + 0x00u)
#define FLASH_ACR_LATENCY_4WS 4u
#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN (1u << 9)
#define FLASH_ACR_DCEN (1u << 10)

/* GPIO (9.4) */
#define GPIOA_BASE 0x48000000u
#define GPIOB_BASE 0x48000400u
#define GPIOC_BASE 0x48000800u
#define GPIO_MODER(b) REG32((b) + 0x00u)
#define GPIO_OSPEEDR(b) REG32((b) + 0x08u)
#define GPIO_PUPDR(b) REG32((b) + 0x0Cu)
#define GPIO_IDR(b) REG32((b) + 0x10u)
#define GPIO_AFRL(b) REG32((b) + 0x20u)
#define GPIO_AFRH(b) REG32((b) + 0x24u)
#define GPIO_MODE_IN 0u
#define GPIO_MODE_AF 2u
#define GPIO_MODE_ANALOG 3u

/* TIM2 (32-bit, the board clock and tach capture) and TIM6 (the sample clock) (29.6, 31.4) */
#define TIM2_BASE 0x40000000u
#define TIM6_BASE 0x40001000u
#define TIM_CR1(b) REG32((b) + 0x00u)
#define TIM_DIER(b) REG32((b) + 0x0Cu)
#define TIM_SR(b) REG32((b) + 0x10u)
#define TIM_EGR(b) REG32((b) + 0x14u)
#define TIM_CCMR1(b) REG32((b) + 0x18u)
#define TIM_CCER(b) REG32((b) + 0x20u)
#define TIM_CNT(b) REG32((b) + 0x24u)
#define TIM_PSC(b) REG32((b) + 0x28u)
#define TIM_ARR(b) REG32((b) + 0x2Cu)
#define TIM_CCR1(b) REG32((b) + 0x34u)
#define TIM_CR1_CEN (1u << 0)
#define TIM_DIER_UIE (1u << 0)
#define TIM_DIER_CC1IE (1u << 1)
#define TIM_SR_UIF (1u << 0)
#define TIM_SR_CC1IF (1u << 1)
#define TIM_EGR_UG (1u << 0)
#define TIM_CCMR1_CC1S_TI1 (1u << 0)
#define TIM_CCMR1_IC1F(f) ((f) << 4)
#define TIM_CCER_CC1E (1u << 0)

/* USART1 (37.8) */
#define USART1_BASE 0x40013800u
#define USART_CR1(b) REG32((b) + 0x00u)
#define USART_CR3(b) REG32((b) + 0x08u)
#define USART_BRR(b) REG32((b) + 0x0Cu)
#define USART_ISR(b) REG32((b) + 0x1Cu)
#define USART_ICR(b) REG32((b) + 0x20u)
#define USART_RDR(b) REG32((b) + 0x24u)
#define USART_TDR(b) REG32((b) + 0x28u)
#define USART_CR1_UE (1u << 0)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE (1u << 7)
#define USART_CR1_FIFOEN (1u << 29)
#define USART_ISR_ORE (1u << 3)
#define USART_ISR_RXNE (1u << 5)
#define USART_ISR_TXE (1u << 7)
#define USART_ICR_ORECF (1u << 3)

/* ADC1, ADC2 and their common block (21.7) */
#define ADC1_BASE 0x50000000u
#define ADC2_BASE 0x50000100u
#define ADC12_COMMON_BASE 0x50000300u
#define ADC_ISR(b) REG32((b) + 0x00u)
#define ADC_CR(b) REG32((b) + 0x08u)
#define ADC_CFGR(b) REG32((b) + 0x0Cu)
#define ADC_CFGR2(b) REG32((b) + 0x10u)
#define ADC_SMPR1(b) REG32((b) + 0x14u)
#define ADC_SMPR2(b) REG32((b) + 0x18u)
#define ADC_SQR1(b) REG32((b) + 0x30u)
#define ADC_DR(b) REG32((b) + 0x40u)
#define ADC_ISR_ADRDY (1u << 0)
#define ADC_ISR_EOC (1u << 2)
#define ADC_ISR_EOS (1u << 3)
#define ADC_CR_ADEN (1u << 0)
#define ADC_CR_ADSTART (1u << 2)
#define ADC_CR_ADVREGEN (1u << 28)
#define ADC_CR_DEEPPWD (1u << 29)
#define ADC_CR_ADCAL (1u << 31)
#define ADC_CFGR_OVRMOD (1u << 12)
#define ADC_CFGR2_ROVSE (1u << 0)
#define ADC_CFGR2_OVSR(r) ((r) << 2)          /* ratio 2^(r+1) */
#define ADC_CFGR2_OVSS(s) ((s) << 5)          /* right shift */
#define ADC_CCR REG32(ADC12_COMMON_BASE + 0x08u)
#define ADC_CCR_CKMODE_HCLK4 (3u << 16)

/* DAC1, DAC2, DAC3 (22.7) */
#define DAC1_BASE 0x50000800u
#define DAC2_BASE 0x50000C00u
#define DAC3_BASE 0x50001000u
#define DAC_CR(b) REG32((b) + 0x00u)
#define DAC_DHR12R1(b) REG32((b) + 0x08u)
#define DAC_DHR12R2(b) REG32((b) + 0x14u)
#define DAC_MCR(b) REG32((b) + 0x3Cu)
#define DAC_CR_EN1 (1u << 0)
#define DAC_CR_EN2 (1u << 16)
#define DAC_MCR_HFSEL_160 (2u << 14)         /* AHB above 160 MHz */
#define DAC_MCR_MODE1_INTERNAL 3u            /* normal mode, to on-chip peripherals, no buffer */

/* OPAMP1 (25.5): a follower of DAC3_CH1, output on PA2 (the fourth correction output) */
#define OPAMP1_CSR REG32(0x40010300u + 0x00u)
#define OPAMP_CSR_OPAEN (1u << 0)
#define OPAMP_CSR_VP_DAC3_CH1 (3u << 2)
#define OPAMP_CSR_VM_FOLLOWER (3u << 5)
#define OPAMP_CSR_HSM (1u << 7)

/* FDCAN1 (44.4) and its message RAM (fixed layout on the G4, 44.3.3) */
#define FDCAN1_BASE 0x40006400u
#define FDCAN_CCCR REG32(FDCAN1_BASE + 0x18u)
#define FDCAN_NBTP REG32(FDCAN1_BASE + 0x1Cu)
#define FDCAN_DBTP REG32(FDCAN1_BASE + 0x0Cu)
#define FDCAN_IR REG32(FDCAN1_BASE + 0x50u)
#define FDCAN_IE REG32(FDCAN1_BASE + 0x54u)
#define FDCAN_ILE REG32(FDCAN1_BASE + 0x5Cu)
#define FDCAN_RXGFC REG32(FDCAN1_BASE + 0x80u)
#define FDCAN_RXF0S REG32(FDCAN1_BASE + 0x90u)
#define FDCAN_RXF0A REG32(FDCAN1_BASE + 0x94u)
#define FDCAN_TXFQS REG32(FDCAN1_BASE + 0xC4u)
#define FDCAN_TXBAR REG32(FDCAN1_BASE + 0xCCu)
#define FDCAN_CCCR_INIT (1u << 0)
#define FDCAN_CCCR_CCE (1u << 1)
#define FDCAN_CCCR_FDOE (1u << 8)
#define FDCAN_CCCR_BRSE (1u << 9)
#define FDCAN_IR_RF0N (1u << 0)
#define FDCAN_IE_RF0NE (1u << 0)
#define FDCAN_RXGFC_LSS(n) ((n) << 16)
#define FDCAN_RXGFC_ANFS_REJECT (2u << 4)
#define FDCAN_RXGFC_ANFE_REJECT (2u << 2)
#define SRAMCAN_BASE 0x4000A400u
#define SRAMCAN_FLS 0x000u                    /* 28 standard filters x 4 bytes */
#define SRAMCAN_RF0 0x0B0u                    /* Rx FIFO 0: 3 x 72 bytes */
#define SRAMCAN_TB 0x278u                     /* Tx buffers: 3 x 72 bytes */
#define SRAMCAN_ELEM 72u

/* IRQ numbers (vector table, 16.3) */
#define IRQ_FDCAN1_IT0 21u
#define IRQ_TIM2 28u
#define IRQ_USART1 37u
#define IRQ_TIM6_DAC 54u
#define N_IRQ 102u

#endif

/* hal_stm32g474.c - amb_hal.h on the STM32G474 (NUCLEO-G474RE), registers from RM0440.
 *
 * Clock: HSI16 -> PLL (M 4, N 85, R 2) = 170 MHz, flash 4 wait states, range 1 boost.
 * Board clock: TIM2 (32 bit) at 170 MHz, extended to 64 bit by its update interrupt; its
 * channel 1 (PA15, AF1) captures the tach's rising edges.  Sample clock: TIM6 update at fs.
 * ADC1 (sensors: IN6..IN9 = PC0..PC3) and ADC2 (control: IN4 PA7, IN5 PC4, IN11 PC5, IN12 PB2),
 * 16x hardware oversampling (a 16-bit result), started together at the sample-clock interrupt.
 * DAC1 CH1 PA4, DAC1 CH2 PA5, DAC2 CH1 PA6, DAC3 CH1 -> OPAMP1 follower -> PA2: corrections.
 * USART1 PA9 TX / PA10 RX (AF7), 3 Mbaud, interrupt-driven rings.  FDCAN1 PA11 RX / PA12 TX
 * (AF9), 500 kbit/s / 5 Mbit/s.  The analog front end (docs/firmware.md) maps +-11 V at the
 * BNC to 0..3.3 V at the pin: V_bnc = (V_pin - 1.65 V) / 0.15. */
#include "hal_stm32g474.h"


#include "amb_hal.h"
#include "regs.h"

#define F_CPU 170000000u
#define VREF 3.3f
#define FE_GAIN 0.15f                         /* front end: V_pin = 1.65 V + 0.15 * V_bnc */
#define FE_MID 1.65f
#define ADC_FULL 65520.0f                     /* 16 x 4095 (16x oversampling, no shift) */
#define DAC_FULL 4095.0f

/* --- clock --------------------------------------------------------------------------------- */
static volatile uint32_t clk_hi;              /* TIM2 overflows */

static void clock_init(void)
{
    RCC_APB1ENR1 |= RCC_APB1ENR1_PWR;
    PWR_CR5 &= ~PWR_CR5_R1MODE;               /* range 1 boost (up to 170 MHz) */
    FLASH_ACR = FLASH_ACR_LATENCY_4WS | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    while ((FLASH_ACR & 0xFu) != FLASH_ACR_LATENCY_4WS)
        ;
    RCC_CR |= RCC_CR_HSION;
    while (!(RCC_CR & RCC_CR_HSIRDY))
        ;
    RCC_PLLCFGR = RCC_PLLCFGR_SRC_HSI16 | RCC_PLLCFGR_M(4u) | RCC_PLLCFGR_N(85u)
                  | RCC_PLLCFGR_R_DIV2 | RCC_PLLCFGR_REN;
    RCC_CR |= RCC_CR_PLLON;
    while (!(RCC_CR & RCC_CR_PLLRDY))
        ;
    RCC_CFGR = RCC_CFGR_HPRE_DIV2 | RCC_CFGR_SW_PLL;   /* through AHB/2 (RM0440 7.2.7) */
    while ((RCC_CFGR & RCC_CFGR_SWS_MASK) != RCC_CFGR_SWS_PLL)
        ;
    for (volatile int i = 0; i < 200; i++)
        ;
    RCC_CFGR = RCC_CFGR_SW_PLL;               /* AHB = APB1 = APB2 = 170 MHz */
}

static void pin_mode(uint32_t port, unsigned pin, uint32_t mode, uint32_t af)
{
    GPIO_MODER(port) = (GPIO_MODER(port) & ~(3u << (2 * pin))) | (mode << (2 * pin));
    GPIO_OSPEEDR(port) |= 3u << (2 * pin);
    if (mode == GPIO_MODE_AF) {
        if (pin < 8)
            GPIO_AFRL(port) = (GPIO_AFRL(port) & ~(0xFu << (4 * pin))) | (af << (4 * pin));
        else
            GPIO_AFRH(port) = (GPIO_AFRH(port) & ~(0xFu << (4 * (pin - 8)))) | (af << (4 * (pin - 8)));
    }
}

int64_t hal_now_ns(void)
{
    uint32_t hi, lo;
    do {
        hi = clk_hi;
        lo = TIM_CNT(TIM2_BASE);
        if ((TIM_SR(TIM2_BASE) & TIM_SR_UIF) && lo < 0x80000000u)
            hi++;                             /* an overflow not yet counted by its IRQ */
    } while (hi != clk_hi && !(TIM_SR(TIM2_BASE) & TIM_SR_UIF));
    uint64_t ticks = ((uint64_t)hi << 32) | lo;
    return (int64_t)(ticks * 100u / 17u);     /* 170 MHz: 100/17 ns per tick */
}

/* --- tach capture (TIM2 CH1) --------------------------------------------------------------- */
static volatile uint16_t tach_edges;
static volatile int64_t tach_last_ns = -1;

void TIM2_IRQHandler(void)
{
    uint32_t sr = TIM_SR(TIM2_BASE);
    if (sr & TIM_SR_CC1IF) {
        uint32_t cap = TIM_CCR1(TIM2_BASE);   /* reading clears CC1IF */
        uint32_t hi = clk_hi;
        if ((sr & TIM_SR_UIF) && cap < 0x80000000u)
            hi++;
        tach_last_ns = (int64_t)((((uint64_t)hi << 32) | cap) * 100u / 17u);
        tach_edges++;
    }
    if (sr & TIM_SR_UIF) {
        TIM_SR(TIM2_BASE) = ~TIM_SR_UIF;
        clk_hi++;
    }
}

void hal_tach_capture(uint16_t *edges, int64_t *last_edge_ns)
{
    irq_off();
    *edges = tach_edges;
    *last_edge_ns = tach_last_ns;
    irq_on();
}

uint16_t hal_pid_off_bits(void) { return 0; }   /* not wired on this board */

/* --- ADC ------------------------------------------------------------------------------------ */
static void adc_enable(uint32_t adc, const uint8_t ch[4])
{
    ADC_CR(adc) &= ~ADC_CR_DEEPPWD;
    ADC_CR(adc) |= ADC_CR_ADVREGEN;
    for (volatile int i = 0; i < 4000; i++)   /* t_ADCVREG_STUP 20 us */
        ;
    ADC_CR(adc) |= ADC_CR_ADCAL;
    while (ADC_CR(adc) & ADC_CR_ADCAL)
        ;
    ADC_CFGR(adc) = ADC_CFGR_OVRMOD;
    ADC_CFGR2(adc) = ADC_CFGR2_ROVSE | ADC_CFGR2_OVSR(3u) | ADC_CFGR2_OVSS(0u);  /* 16x */
    ADC_SMPR1(adc) = 0;                       /* 2.5 cycles: the front end drives the pins */
    ADC_SMPR2(adc) = 0;
    ADC_SQR1(adc) = 3u | ((uint32_t)ch[0] << 6) | ((uint32_t)ch[1] << 12) | ((uint32_t)ch[2] << 18)
                    | ((uint32_t)ch[3] << 24);
    ADC_ISR(adc) = ADC_ISR_ADRDY;
    ADC_CR(adc) |= ADC_CR_ADEN;
    while (!(ADC_ISR(adc) & ADC_ISR_ADRDY))
        ;
}

static float adc_volts(uint32_t raw)
{
    return ((float)raw * (VREF / ADC_FULL) - FE_MID) / FE_GAIN;
}

void hal_adc_read(float sensor[4], float control[4], float *tach)
{
    ADC_CR(ADC1_BASE) |= ADC_CR_ADSTART;
    ADC_CR(ADC2_BASE) |= ADC_CR_ADSTART;
    for (int i = 0; i < 4; i++) {
        while (!(ADC_ISR(ADC1_BASE) & ADC_ISR_EOC))
            ;
        sensor[i] = adc_volts(ADC_DR(ADC1_BASE));
        while (!(ADC_ISR(ADC2_BASE) & ADC_ISR_EOC))
            ;
        control[i] = adc_volts(ADC_DR(ADC2_BASE));
    }
    *tach = (GPIO_IDR(GPIOA_BASE) & (1u << 15)) ? 5.0f : 0.0f;
}

/* --- DAC ------------------------------------------------------------------------------------ */
static uint32_t dac_code(float v)
{
    float c = (FE_MID + FE_GAIN * v) * (DAC_FULL / VREF);
    if (!(c > 0.0f))
        return 0;                             /* NaN too */
    if (c > DAC_FULL)
        return 4095u;
    return (uint32_t)(c + 0.5f);
}

void hal_dac_write(const float corr[4])
{
    DAC_DHR12R1(DAC1_BASE) = dac_code(corr[0]);
    DAC_DHR12R2(DAC1_BASE) = dac_code(corr[1]);
    DAC_DHR12R1(DAC2_BASE) = dac_code(corr[2]);
    DAC_DHR12R1(DAC3_BASE) = dac_code(corr[3]);
}

/* --- USART1 --------------------------------------------------------------------------------- */
#define AMB_UART_RING 1024u
#include "uart_ring.h"
static amb_ring_t tx, rx;
volatile uint32_t hal_rx_overruns;

void USART1_IRQHandler(void)
{
    uint32_t isr = USART_ISR(USART1_BASE);
    if (isr & USART_ISR_ORE) {
        USART_ICR(USART1_BASE) = USART_ICR_ORECF;
        hal_rx_overruns++;
    }
    while (USART_ISR(USART1_BASE) & USART_ISR_RXNE) {
        if (!ring_put(&rx, (uint8_t)USART_RDR(USART1_BASE)))
            hal_rx_overruns++;
    }
    while ((USART_ISR(USART1_BASE) & USART_ISR_TXE) && !ring_empty(&tx))
        USART_TDR(USART1_BASE) = ring_take(&tx);
    if (ring_empty(&tx))
        USART_CR1(USART1_BASE) &= ~USART_CR1_TXEIE;
}

size_t hal_uart_tx_room(void) { return ring_room(&tx); }

void hal_uart_write(const uint8_t *p, size_t n)
{
    ring_write(&tx, p, n);
    USART_CR1(USART1_BASE) |= USART_CR1_TXEIE;
}

size_t hal_uart_read(uint8_t *p, size_t n) { return ring_read(&rx, p, n); }

/* --- FDCAN1 --------------------------------------------------------------------------------- */
#define SRAMCAN(off) REG32(SRAMCAN_BASE + (off))

static uint32_t dlc_of(size_t len) { return len == 64 ? 15u : len == 32 ? 13u : 8u; }
static size_t len_of(uint32_t dlc)
{
    static const uint8_t t[16] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};
    return t[dlc & 15u];
}

static void can_init(uint32_t id_base)
{
    RCC_CCIPR = (RCC_CCIPR & ~RCC_CCIPR_FDCAN_MASK) | RCC_CCIPR_FDCAN_PCLK1;
    RCC_APB1ENR1 |= RCC_APB1ENR1_FDCAN;
    pin_mode(GPIOA_BASE, 11, GPIO_MODE_AF, 9);
    pin_mode(GPIOA_BASE, 12, GPIO_MODE_AF, 9);
    FDCAN_CCCR |= FDCAN_CCCR_INIT;
    while (!(FDCAN_CCCR & FDCAN_CCCR_INIT))
        ;
    FDCAN_CCCR |= FDCAN_CCCR_CCE | FDCAN_CCCR_FDOE | FDCAN_CCCR_BRSE;
    /* nominal 500 kbit/s: 170 MHz / 2 = 85 MHz, 170 tq (1 + 135 + 34), SJW 34 */
    FDCAN_NBTP = (33u << 25) | (1u << 16) | (134u << 8) | 33u;
    /* data 5 Mbit/s: 170 MHz, 34 tq (1 + 25 + 8), SJW 8, transceiver delay compensation */
    FDCAN_DBTP = (1u << 23) | (0u << 16) | (24u << 8) | (7u << 4) | 7u;
    REG32(FDCAN1_BASE + 0x48u) = 25u << 8;    /* TDCR.TDCO = DTSEG1 + 1 */
    /* one standard filter: the command id into Rx FIFO 0; everything else rejected */
    SRAMCAN(SRAMCAN_FLS) = (2u << 30) | (1u << 27) | ((id_base & 0x7FFu) << 16) | 0x7FFu;
    FDCAN_RXGFC = FDCAN_RXGFC_LSS(1u) | FDCAN_RXGFC_ANFS_REJECT | FDCAN_RXGFC_ANFE_REJECT;
    FDCAN_IE = FDCAN_IE_RF0NE;
    FDCAN_ILE = 1u;                           /* interrupt line 0 */
    FDCAN_CCCR &= ~FDCAN_CCCR_INIT;
}

int hal_can_send(uint32_t id, const uint8_t *data, size_t len)
{
    uint32_t fqs = FDCAN_TXFQS;
    if (fqs & (1u << 21))                     /* TFQF: the Tx FIFO is full */
        return 0;
    uint32_t idx = (fqs >> 16) & 3u;
    uint32_t e = SRAMCAN_TB + idx * SRAMCAN_ELEM;
    SRAMCAN(e) = (id & 0x7FFu) << 18;
    SRAMCAN(e + 4u) = (1u << 21) | (1u << 20) | (dlc_of(len) << 16);   /* FDF, BRS, DLC */
    for (size_t i = 0; i < len; i += 4)
        SRAMCAN(e + 8u + i) = (uint32_t)data[i] | ((uint32_t)data[i + 1] << 8)
                              | ((uint32_t)data[i + 2] << 16) | ((uint32_t)data[i + 3] << 24);
    FDCAN_TXBAR = 1u << idx;
    return 1;
}

/* the board's firmware state: the CAN receive interrupt hands frames to it */
static amb_fw_t *can_fw;

void FDCAN1_IT0_IRQHandler(void)
{
    FDCAN_IR = FDCAN_IR_RF0N;
    while (FDCAN_RXF0S & 0x7Fu) {
        uint32_t gi = (FDCAN_RXF0S >> 8) & 3u;
        uint32_t e = SRAMCAN_RF0 + gi * SRAMCAN_ELEM;
        uint32_t r0 = SRAMCAN(e), r1 = SRAMCAN(e + 4u);
        uint8_t buf[64];
        size_t n = len_of(r1 >> 16);
        for (size_t i = 0; i < n; i += 4) {
            uint32_t w = SRAMCAN(e + 8u + i);
            buf[i] = (uint8_t)w; buf[i + 1] = (uint8_t)(w >> 8);
            buf[i + 2] = (uint8_t)(w >> 16); buf[i + 3] = (uint8_t)(w >> 24);
        }
        FDCAN_RXF0A = gi;
        if (can_fw)
            amb_fw_on_can(can_fw, (r0 >> 18) & 0x7FFu, buf, n);   /* same priority as TIM6 */
    }
}

/* --- bring-up ------------------------------------------------------------------------------ */
void board_init(amb_fw_t *fw, float fs, uint32_t baud, int use_can, uint32_t can_id_base)
{
    clock_init();
    RCC_AHB2ENR |= RCC_AHB2ENR_GPIOA | RCC_AHB2ENR_GPIOB | RCC_AHB2ENR_GPIOC | RCC_AHB2ENR_ADC12
                   | RCC_AHB2ENR_DAC1 | RCC_AHB2ENR_DAC2 | RCC_AHB2ENR_DAC3;
    RCC_APB1ENR1 |= RCC_APB1ENR1_TIM2 | RCC_APB1ENR1_TIM6;
    RCC_APB2ENR |= RCC_APB2ENR_SYSCFG | RCC_APB2ENR_USART1;
    RCC_CCIPR = (RCC_CCIPR & ~RCC_CCIPR_ADC12_MASK) | RCC_CCIPR_ADC12_SYSCLK;

    /* analog pins */
    for (unsigned p = 0; p < 4; p++)
        pin_mode(GPIOC_BASE, p, GPIO_MODE_ANALOG, 0);           /* PC0..PC3: sensors */
    pin_mode(GPIOA_BASE, 7, GPIO_MODE_ANALOG, 0);
    pin_mode(GPIOC_BASE, 4, GPIO_MODE_ANALOG, 0);
    pin_mode(GPIOC_BASE, 5, GPIO_MODE_ANALOG, 0);
    pin_mode(GPIOB_BASE, 2, GPIO_MODE_ANALOG, 0);               /* control voltages */
    pin_mode(GPIOA_BASE, 4, GPIO_MODE_ANALOG, 0);
    pin_mode(GPIOA_BASE, 5, GPIO_MODE_ANALOG, 0);
    pin_mode(GPIOA_BASE, 6, GPIO_MODE_ANALOG, 0);
    pin_mode(GPIOA_BASE, 2, GPIO_MODE_ANALOG, 0);               /* corrections */

    /* DACs: 0 V at the BNC before anything is armed */
    DAC_MCR(DAC1_BASE) = DAC_MCR_HFSEL_160;
    DAC_MCR(DAC2_BASE) = DAC_MCR_HFSEL_160;
    DAC_MCR(DAC3_BASE) = DAC_MCR_HFSEL_160 | DAC_MCR_MODE1_INTERNAL;
    static const float zero[4] = {0.0f, 0.0f, 0.0f, 0.0f};
    hal_dac_write(zero);
    DAC_CR(DAC1_BASE) = DAC_CR_EN1 | DAC_CR_EN2;
    DAC_CR(DAC2_BASE) = DAC_CR_EN1;
    DAC_CR(DAC3_BASE) = DAC_CR_EN1;
    OPAMP1_CSR = OPAMP_CSR_VP_DAC3_CH1 | OPAMP_CSR_VM_FOLLOWER | OPAMP_CSR_HSM | OPAMP_CSR_OPAEN;

    ADC_CCR = ADC_CCR_CKMODE_HCLK4;                             /* 42.5 MHz */
    static const uint8_t ch1[4] = {6, 7, 8, 9}, ch2[4] = {4, 5, 11, 12};
    adc_enable(ADC1_BASE, ch1);
    adc_enable(ADC2_BASE, ch2);

    /* TIM2: free-running board clock + tach capture on PA15 (AF1), rising edges, filtered */
    pin_mode(GPIOA_BASE, 15, GPIO_MODE_AF, 1);
    TIM_PSC(TIM2_BASE) = 0;
    TIM_ARR(TIM2_BASE) = 0xFFFFFFFFu;
    TIM_CCMR1(TIM2_BASE) = TIM_CCMR1_CC1S_TI1 | TIM_CCMR1_IC1F(3u);
    TIM_CCER(TIM2_BASE) = TIM_CCER_CC1E;
    TIM_EGR(TIM2_BASE) = TIM_EGR_UG;
    TIM_SR(TIM2_BASE) = 0;
    TIM_DIER(TIM2_BASE) = TIM_DIER_UIE | TIM_DIER_CC1IE;
    TIM_CR1(TIM2_BASE) = TIM_CR1_CEN;

    /* USART1: PA9 TX, PA10 RX (AF7) */
    pin_mode(GPIOA_BASE, 9, GPIO_MODE_AF, 7);
    pin_mode(GPIOA_BASE, 10, GPIO_MODE_AF, 7);
    USART_BRR(USART1_BASE) = (F_CPU + baud / 2u) / baud;
    USART_CR1(USART1_BASE) = USART_CR1_FIFOEN | USART_CR1_RE | USART_CR1_TE | USART_CR1_RXNEIE
                             | USART_CR1_UE;

    if (use_can) {
        can_fw = fw;
        can_init(can_id_base);
    }

    /* TIM6: the sample clock, 85 MHz / (ARR + 1) = fs */
    TIM_PSC(TIM6_BASE) = 1;
    TIM_ARR(TIM6_BASE) = (uint32_t)(85e6f / fs + 0.5f) - 1u;
    TIM_EGR(TIM6_BASE) = TIM_EGR_UG;
    TIM_SR(TIM6_BASE) = 0;
    TIM_DIER(TIM6_BASE) = TIM_DIER_UIE;

    nvic_enable(IRQ_TIM2, 0x00);              /* the clock: short, above everything */
    nvic_enable(IRQ_TIM6_DAC, 0x40);          /* the sample clock */
    nvic_enable(IRQ_FDCAN1_IT0, 0x40);        /* commands on CAN: same level, never nested */
    nvic_enable(IRQ_USART1, 0x80);            /* bytes only; parsed in the main loop */
    TIM_CR1(TIM6_BASE) = TIM_CR1_CEN;
}

int sample_clock_pending_clear(void)
{
    if (TIM_SR(TIM6_BASE) & TIM_SR_UIF) {
        TIM_SR(TIM6_BASE) = ~TIM_SR_UIF;
        return 1;
    }
    return 0;
}

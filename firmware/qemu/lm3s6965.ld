/* QEMU lm3s6965evb: 256 KiB flash at 0, 64 KiB SRAM at 0x20000000 (LM3S6965 data sheet, 2.4). */
ENTRY(Reset_Handler)
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 256K
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 64K
}
INCLUDE cortexm.ld

# firmware/: the board's end of the wire in C (docs/firmware.md).
#   make -C firmware host      build/libambcore.so (the core for amb-hil serve --board c)
#   make -C firmware fuzz      build/fuzz_parser (ASan + UBSan)
#   make -C firmware firmware  the STM32G474 .elf/.bin (needs arm-none-eabi-gcc)
#   make -C firmware qemu      the QEMU smoke-test image (lm3s6965evb with a Cortex-M4F)
CC       ?= cc
BUILD    ?= build
CORE     := core/amb_wire.c core/amb_board.c core/amb_fw.c
CORE_H   := core/amb_wire.h core/amb_board.h core/amb_fw.h core/amb_hal.h
WARN     := -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wconversion -Wno-sign-conversion
CSTD     := -std=c11 -ffp-contract=off
HOST_CFLAGS := $(CSTD) $(WARN) -O2 -fPIC -Icore

.PHONY: host fuzz firmware qemu qemu-cost clean

# --- cross build (arm-none-eabi-gcc): a Cortex-M4F, no libc (the core needs only the compiler) ---
ARM_CC   ?= arm-none-eabi-gcc
ARM_SIZE ?= arm-none-eabi-size
ARM_OBJCOPY ?= arm-none-eabi-objcopy
ARM_FLAGS := -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard $(CSTD) -O2 -g \
             -ffreestanding -fno-builtin-printf -ffunction-sections -fdata-sections $(WARN) \
             -Wno-double-promotion -Icore -Icortexm
ARM_LD    = -nostdlib -Wl,--gc-sections -Wl,-Map=$(basename $@).map -Lcortexm -lgcc
F_CPU_HZ := 170000000
G474_SRC := $(CORE) cortexm/crt.c stm32g474/hal_stm32g474.c stm32g474/main.c
G474_ELF := $(BUILD)/ambalance-g474.elf

host: $(BUILD)/libambcore.so

$(BUILD)/libambcore.so: $(CORE) $(CORE_H) host/hal_host.c host/host_api.c | $(BUILD)
	$(CC) $(HOST_CFLAGS) -shared -o $@ $(CORE) host/hal_host.c host/host_api.c -lm

fuzz: $(BUILD)/fuzz_parser

$(BUILD)/fuzz_parser: $(CORE) $(CORE_H) host/hal_host.c host/fuzz_parser.c | $(BUILD)
	$(CC) $(CSTD) $(WARN) -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined \
	  -fno-sanitize-recover=all -Icore -o $@ $(CORE) host/hal_host.c host/fuzz_parser.c -lm

firmware: $(G474_ELF)
	$(ARM_OBJCOPY) -O binary $(G474_ELF) $(BUILD)/ambalance-g474.bin
	@$(ARM_SIZE) $(G474_ELF)
	@echo "ambalance-g474.bin: $$(stat -c %s $(BUILD)/ambalance-g474.bin) bytes (flash 524288)"
	@echo "cycle budget per sample at $(F_CPU_HZ) Hz: 2 kHz $$(( $(F_CPU_HZ) / 2000 )) cycles (500 us), 20 kHz $$(( $(F_CPU_HZ) / 20000 )) cycles (50 us)"

$(G474_ELF): $(G474_SRC) $(CORE_H) stm32g474/regs.h stm32g474/hal_stm32g474.h cortexm/cm4.h cortexm/uart_ring.h stm32g474/stm32g474re.ld cortexm/cortexm.ld | $(BUILD)
	$(ARM_CC) $(ARM_FLAGS) -Istm32g474 -Tstm32g474/stm32g474re.ld -o $@ $(G474_SRC) $(ARM_LD)

QEMU_SRC := $(CORE) cortexm/crt.c qemu/main.c
QEMU_ELF := $(BUILD)/ambalance-qemu-$(QEMU_FS)hz.elf
QEMU_FS  ?= 2000

qemu: $(QEMU_ELF)
	@$(ARM_SIZE) $(QEMU_ELF)

$(QEMU_ELF): $(QEMU_SRC) $(CORE_H) cortexm/cm4.h cortexm/uart_ring.h qemu/lm3s6965.ld cortexm/cortexm.ld | $(BUILD)
	$(ARM_CC) $(ARM_FLAGS) -DAMB_FS=$(QEMU_FS)u -Tqemu/lm3s6965.ld -o $@ $(QEMU_SRC) $(ARM_LD)

# instructions per sample on the emulated M4F: the self-test image (a PC inside the firmware)
# under qemu -icount shift=0 (1 ns of virtual time per instruction; SysTick counts 12 MHz).
# QEMU runs until its health log has a complete line with at least QEMU_COST_N samples (past
# the self-test's first stall and re-arm at 5,000), at most QEMU_COST_S s: the same figures on
# a quiet or a busy machine (a fixed 6 s reached 5,000 samples at 20 kHz on a busy one, and
# the log's last line could be cut mid-number); the line read is never the log's last one
QEMU_COST_S ?= 120
QEMU_COST_N ?= 6000
qemu-cost: | $(BUILD)
	@for fs in 2000 20000; do \
	  $(ARM_CC) $(ARM_FLAGS) -DAMB_FS=$${fs}u -DAMB_SELFTEST=1 -Tqemu/lm3s6965.ld \
	    -o $(BUILD)/ambalance-qemu-cost-$$fs.elf $(QEMU_SRC) -nostdlib -Wl,--gc-sections -Lcortexm -lgcc || exit 1; \
	  log=$(BUILD)/cost-$$fs.log; rm -f $$log; \
	  qemu-system-arm -M lm3s6965evb -cpu cortex-m4 -icount shift=0 -nographic \
	    -monitor none -kernel $(BUILD)/ambalance-qemu-cost-$$fs.elf -serial null \
	    -serial file:$$log >/dev/null 2>&1 & pid=$$!; n=0; \
	  until sed '$$d' $$log 2>/dev/null | awk -F'isr_n=' -v m=$(QEMU_COST_N) 'NF > 1 && $$2 + 0 >= m { f = 1 } END { exit !f }'; do \
	    if [ $$n -ge $$(( $(QEMU_COST_S) * 10 )) ] || ! kill -0 $$pid 2>/dev/null; then break; fi; \
	    sleep 0.1; n=$$((n + 1)); done; \
	  kill $$pid 2>/dev/null; wait $$pid 2>/dev/null; \
	  sed '$$d' $$log | grep 'isr_n=' | tail -n 1 | tr ' ' '\n' | awk -F= -v fs=$$fs -v m=$(QEMU_COST_N) -v s=$(QEMU_COST_S) ' \
	    {v[$$1]=$$2} END { k=1e9/12e6; \
	      if (v["isr_n"] < m || v["cmd_n"] == 0) { printf "qemu-cost: %d samples, %d commands at %d Hz within %d s; expected at least %d samples and a command\n", v["isr_n"], v["cmd_n"], fs, s, m; exit 1 } \
	      printf "qemu-cost %d Hz: sample interrupt %.0f instructions mean, %.0f max (%d samples); command %.0f mean, %.0f max (%d commands); budget at 170 MHz %d cycles\n", \
	        fs, v["isr_ct_sum"]*k/v["isr_n"], v["isr_ct_max"]*k, v["isr_n"], v["cmd_ct_sum"]*k/v["cmd_n"], v["cmd_ct_max"]*k, v["cmd_n"], 170e6/fs }' || exit 1; \
	done

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)

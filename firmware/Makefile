# motorid firmware for an Arduino Uno (ATmega328P, 16 MHz) and its tools.
#
#   make                      build/motorid-uno.elf and .hex
#   make size                 flash and RAM use (fails above 8 KB flash or 1 KB RAM)
#   make flash PORT=/dev/ttyACM0   upload with avrdude through the Uno bootloader
#   make test                 host unit tests of core/ (ASan + UBSan), protocol vectors
#   make sim                  build/uno-sim, the simavr harness (firmware in the loop)
#
# Hardware settings (reported to the host in INFO):
#   BAUD=1000000|115200  ENCODER_CPR=counts/rev after x4  SUPPLY_MV=bridge supply
#   PWM_PRESCALER=1 (62.5 kHz, TB6612FNG) | 8 (7.8 kHz, L298N)
# A different setting needs its own BUILD folder, e.g. make BAUD=115200 BUILD=build/115200.

MCU ?= atmega328p
F_CPU ?= 16000000UL
BAUD ?= 1000000
# keep ENCODER_CPR's and SUPPLY_MV's defaults equal to those of core/device.h
ENCODER_CPR ?= 4000
SUPPLY_MV ?= 12000
PWM_PRESCALER ?= 1
BUILD ?= build
PORT ?= /dev/ttyACM0
PYTHON ?= python3

FLASH_LIMIT := 8192
RAM_LIMIT := 1024

CC := avr-gcc
OBJCOPY := avr-objcopy
AVRSIZE := avr-size
HOSTCC ?= gcc

# core/hal.h includes the port's hal_port.h from the include path: avr/ here, test/ on the host.
CONFIG := -DF_CPU=$(F_CPU) -DBAUD=$(BAUD)UL -DDEVICE_ENCODER_CPR=$(ENCODER_CPR)u \
          -DDEVICE_SUPPLY_MV=$(SUPPLY_MV)u -DPWM_PRESCALER=$(PWM_PRESCALER)
CFLAGS := -mmcu=$(MCU) $(CONFIG) -Iavr -std=c99 -Os -Wall -Wextra -Werror -flto \
          -ffunction-sections -fdata-sections
LDFLAGS := -mmcu=$(MCU) -Os -Wall -Wextra -Werror -flto -Wl,--gc-sections

FW_SRC := core/crc16.c core/frame.c core/excitation.c core/device.c avr/hal_avr.c avr/main.c
FW_OBJ := $(patsubst %.c,$(BUILD)/avr-obj/%.o,$(FW_SRC))
HEADERS := $(wildcard core/*.h avr/*.h)
ELF := $(BUILD)/motorid-uno.elf
HEX := $(BUILD)/motorid-uno.hex

HOST_SRC := core/crc16.c core/frame.c core/excitation.c core/device.c test/fake_hal.c \
            test/test_core.c
HOST_CFLAGS := -std=c99 -g -O1 -Wall -Wextra -Werror -fsanitize=address,undefined \
               -fno-sanitize-recover=all -fno-omit-frame-pointer
TEST_BIN := $(BUILD)/host/test_core
PRBS_VECTORS := $(BUILD)/host/prbs.txt

SIM_BIN := $(BUILD)/uno-sim
SIM_CFLAGS := -std=gnu99 -O2 -Wall -Wextra -Werror -I/usr/include/simavr
SIM_LIBS := -lsimavrparts -lsimavr -lpthread -lutil -lm

.PHONY: all size flash test sim clean FORCE

all: $(ELF) $(HEX)

# rebuild when a hardware setting changes
$(BUILD)/config.txt: FORCE
	@mkdir -p $(BUILD)
	@echo '$(CFLAGS)' | cmp -s - $@ || echo '$(CFLAGS)' > $@

$(BUILD)/avr-obj/%.o: %.c $(HEADERS) $(BUILD)/config.txt
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $< -o $@

$(ELF): $(FW_OBJ)
	$(CC) $(LDFLAGS) $^ -o $@

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(ELF)
	@$(AVRSIZE) -A $(ELF) | awk -v fl=$(FLASH_LIMIT) -v rl=$(RAM_LIMIT) ' \
	  $$1 == ".text" || $$1 == ".data" { flash += $$2 } \
	  $$1 == ".data" || $$1 == ".bss" || $$1 == ".noinit" { ram += $$2 } \
	  END { printf "flash: %d bytes (limit %d)\nram: %d bytes (limit %d)\n", flash, fl, ram, rl; \
	        if (flash > fl || ram > rl) { print "over the size limit"; exit 1 } }'

flash: $(HEX)
	avrdude -p m328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$(HEX):i

$(TEST_BIN): $(HOST_SRC) $(HEADERS) test/fake_hal.h test/hal_port.h
	@mkdir -p $(dir $@)
	$(HOSTCC) $(HOST_CFLAGS) -Itest -DDEVICE_ENCODER_CPR=$(ENCODER_CPR)u \
	  -DDEVICE_SUPPLY_MV=$(SUPPLY_MV)u $(HOST_SRC) -o $@

$(PRBS_VECTORS): test/prbs_vectors.py
	@mkdir -p $(dir $@)
	$(PYTHON) test/prbs_vectors.py $@

test: $(TEST_BIN) $(PRBS_VECTORS)
	$(TEST_BIN) ../tests/vectors/frames.txt ../tests/vectors/crc.txt $(PRBS_VECTORS)

$(SIM_BIN): sim/uno_sim.c sim/motor_plant.c sim/motor_plant.h
	@mkdir -p $(dir $@)
	$(HOSTCC) $(SIM_CFLAGS) sim/uno_sim.c sim/motor_plant.c -o $@ $(SIM_LIBS)

sim: $(SIM_BIN) $(ELF)

clean:
	rm -rf $(BUILD)

# Firmware of the towing-kite EKF + network for the Cortex-M3 (QEMU mps2-an385).
#
#   make GEN_DIR=results/firmware/<model> BUILD_DIR=<dir outside firmware/> [NN=float|q15]
#        [STACK_RESERVE=bytes] [TARGET=name] [EXTRA_CFLAGS=...]
#
# GEN_DIR holds the generated ekf_model.c/.h, ekf_params.h, nn_config.h, nn_weights.h, nn_weights_q.h
# (towkite.embedded.codegen). The ELF is $(BUILD_DIR)/$(TARGET).elf.

FW_DIR := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

ifndef GEN_DIR
$(error GEN_DIR is not set: give the directory of the generated headers, e.g. GEN_DIR=results/firmware/nn_eta0)
endif
ifndef BUILD_DIR
$(error BUILD_DIR is not set: give a build directory outside firmware/)
endif
ifneq ($(filter $(FW_DIR)/%,$(abspath $(BUILD_DIR))/),)
$(error BUILD_DIR must lie outside the source tree $(FW_DIR))
endif

NN ?= float
STACK_RESERVE ?= 4096
ifeq ($(NN),float)
  NN_FIXED := 0
  TARGET ?= firmware
else ifeq ($(NN),q15)
  NN_FIXED := 1
  TARGET ?= firmware_q
else
  $(error NN must be float or q15, got '$(NN)')
endif

OBJ_DIR := $(abspath $(BUILD_DIR))/obj-$(TARGET)

CROSS ?= arm-none-eabi-
CC := $(CROSS)gcc
SIZE := $(CROSS)size

ARCH := -mcpu=cortex-m3 -mthumb -mfloat-abi=soft
CFLAGS := $(ARCH) -std=c11 -Os -g -fsingle-precision-constant -Wdouble-promotion -Werror=double-promotion \
          -Wall -Wextra -ffunction-sections -fdata-sections -fno-common \
          -DNN_FIXED=$(NN_FIXED) -I$(FW_DIR)/src -I$(abspath $(GEN_DIR)) $(EXTRA_CFLAGS)
# CasADi's generated code: the same maths flags, fewer style warnings.
GEN_CFLAGS := $(filter-out -Wall -Wextra,$(CFLAGS)) -Wno-unused-parameter -include $(FW_DIR)/src/fastmath.h
# The networks' inner loops are short and fixed: unrolling pays.
NN_CFLAGS := -O2
LDFLAGS := $(ARCH) -T$(FW_DIR)/linker.ld -nostartfiles -specs=nano.specs -specs=nosys.specs \
           -Wl,--gc-sections -Wl,--defsym=__stack_size=$(STACK_RESERVE) -Wl,--print-memory-usage \
           -Wl,-Map=$(OBJ_DIR)/$(TARGET).map
LDLIBS := -lm

LINK ?= uart
ifeq ($(LINK),uart)
  LINK_SRC := uart.c
else ifeq ($(LINK),semihost)
  LINK_SRC := link_semihost.c
else
  $(error LINK must be uart or semihost, got '$(LINK)')
endif
SRCS := startup.c main.c node.c ekf.c controller.c protocol.c crc16.c $(LINK_SRC) systick.c stack.c semihost.c fastmath.c
ifeq ($(NN_FIXED),1)
  SRCS += nn_q15.c
else
  SRCS += nn_f32.c
endif

OBJS := $(addprefix $(OBJ_DIR)/,$(SRCS:.c=.o)) $(OBJ_DIR)/ekf_model.o
ELF := $(abspath $(BUILD_DIR))/$(TARGET).elf
GEN_HDRS := $(wildcard $(abspath $(GEN_DIR))/*.h)

# Flags stamp: rewritten (at parse time) only when the compiler, flags or sources list differ from the last
# build in OBJ_DIR, so a change of CFLAGS / EXTRA_CFLAGS / STACK_RESERVE rebuilds every object and relinks.
# Every object and the ELF also depend on this Makefile itself.
FLAGS_STAMP := $(OBJ_DIR)/flags.stamp
BUILD_FLAGS := CC=$(CC) CFLAGS=$(CFLAGS) NN_CFLAGS=$(NN_CFLAGS) GEN_CFLAGS=$(GEN_CFLAGS) LDFLAGS=$(LDFLAGS) \
               LDLIBS=$(LDLIBS) SRCS=$(SRCS)
ifneq ($(file < $(FLAGS_STAMP)),$(BUILD_FLAGS))
  $(shell mkdir -p $(OBJ_DIR))
  $(file > $(FLAGS_STAMP),$(BUILD_FLAGS))
endif
BUILD_DEPS := $(FLAGS_STAMP) $(abspath $(MAKEFILE_LIST))

.PHONY: all size clean
all: $(ELF)

$(ELF): $(OBJS) $(FW_DIR)/linker.ld $(BUILD_DEPS)
	$(CC) $(LDFLAGS) -o $@ $(OBJS) $(LDLIBS)

$(OBJ_DIR)/%.o: $(FW_DIR)/src/%.c $(wildcard $(FW_DIR)/src/*.h) $(GEN_HDRS) $(BUILD_DEPS) | $(OBJ_DIR)
	$(CC) $(CFLAGS) -c -o $@ $<

$(OBJ_DIR)/nn_f32.o $(OBJ_DIR)/nn_q15.o: CFLAGS += $(NN_CFLAGS)

$(OBJ_DIR)/ekf_model.o: $(abspath $(GEN_DIR))/ekf_model.c $(GEN_HDRS) $(BUILD_DEPS) | $(OBJ_DIR)
	$(CC) $(GEN_CFLAGS) -c -o $@ $<

$(OBJ_DIR):
	mkdir -p $@

size: $(ELF)
	$(SIZE) -A $(ELF)

clean:
	rm -rf $(OBJ_DIR) $(ELF)

# Firmware of the towing-kite EKF + network for the Cortex-M3 (QEMU mps2-an385).
#
#   make GEN_DIR=results/firmware/<model> BUILD_DIR=<dir outside firmware/> [NN=float|q15]
#        [STACK_RESERVE=bytes] [TARGET=name] [EXTRA_CFLAGS=...]
#
# GEN_DIR holds the generated ekf_model.c/.h, ekf_params.h, nn_config.h, nn_weights.h, nn_weights_q.h
# (towkite.embedded.codegen). The ELF is $(BUILD_DIR)/$(TARGET).elf.
#
# Paths are data. make expands `$` in a variable's value, splits words at blanks and hands recipes to a shell, so a
# path holding `$(...)`, a blank or a quote would run as code or break the build. This Makefile reads GEN_DIR and
# BUILD_DIR unexpanded ($(value ...)) and refuses them, its own directory and the working directory unless they
# consist of PATH_CHARS only. towkite.embedded.firmware.build_firmware builds from any path: it runs make in a
# directory of its own whose fixed names (firmware, gen, build) link to the real ones.
#
# The image does not depend on where the checkout lies: the working directory is mapped to `.`, an absolute
# firmware directory to `firmware` and an absolute GEN_DIR to `gen` in the debug information (-ffile-prefix-map),
# the only place paths are recorded.

ifneq ($(words $(value MAKEFILE_LIST)),1)
$(error the path of the firmware Makefile holds a blank, which make cannot carry: build from a path of \
  [A-Za-z0-9/._+-] only, or with towkite.embedded.firmware.build_firmware)
endif
FW_DIR := $(patsubst %/,%,$(dir $(value MAKEFILE_LIST)))

ifndef GEN_DIR
$(error GEN_DIR is not set: give the directory of the generated headers, e.g. GEN_DIR=results/firmware/nn_eta0)
endif
ifndef BUILD_DIR
$(error BUILD_DIR is not set: give a build directory outside firmware/)
endif

# The characters a path may hold here; any other (a blank, $, quotes, parentheses, %, :, ...) is refused.
PATH_CHARS := a b c d e f g h i j k l m n o p q r s t u v w x y z A B C D E F G H I J K L M N O P Q R S T U V W X Y Z \
              0 1 2 3 4 5 6 7 8 9 / . _ + -
# $(call strip_chars,text,chars): text without any of the (blank-separated) chars. Arguments of call are expanded
# once and its parameters are not expanded again, so a `$` in text stays text.
strip_chars = $(if $(2),$(call strip_chars,$(subst $(firstword $(2)),,$(1)),$(wordlist 2,$(words $(2)),$(2))),$(1))
# $(call check_path,name,value): stop naming the variable, its value and the fix unless value is one word of PATH_CHARS.
check_path = $(if $(or $(filter-out 1,$(words $(2))),$(call strip_chars,$(2),$(PATH_CHARS))),$(error $(1) = \
  '$(2)' holds characters make cannot carry as a path (anything but [A-Za-z0-9/._+-]): build from a path without \
  them, or with towkite.embedded.firmware.build_firmware, which builds from any path))
$(call check_path,GEN_DIR,$(value GEN_DIR))
$(call check_path,BUILD_DIR,$(value BUILD_DIR))
$(call check_path,the working directory (CURDIR),$(CURDIR))
$(call check_path,the Makefile's directory,$(FW_DIR))
GEN := $(patsubst %/,%,$(value GEN_DIR))
BUILD := $(patsubst %/,%,$(value BUILD_DIR))

ifneq ($(filter $(abspath $(FW_DIR))/%,$(abspath $(BUILD))/),)
$(error BUILD_DIR must lie outside the source tree $(abspath $(FW_DIR)))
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

$(call check_path,TARGET,$(value TARGET))
OBJ_DIR := $(BUILD)/obj-$(TARGET)

CROSS ?= arm-none-eabi-
CC := $(CROSS)gcc
SIZE := $(CROSS)size

# Paths in the debug information: the working directory becomes `.` (CWD_MAP, given in the recipes rather than
# CFLAGS: every working directory maps to the same `.`, so it is no build flag of the stamp), an absolute firmware
# directory `firmware` and an absolute GEN_DIR `gen`; relative paths stay as given. GCC applies the last matching
# map, so the specific ones follow CWD_MAP. Code and data do not change: only the debug sections record paths.
CWD_MAP := -ffile-prefix-map=$(CURDIR)=.
PREFIX_MAPS := $(if $(filter /%,$(FW_DIR)),-ffile-prefix-map=$(FW_DIR)=firmware) \
               $(if $(filter /%,$(GEN)),-ffile-prefix-map=$(GEN)=gen)

ARCH := -mcpu=cortex-m3 -mthumb -mfloat-abi=soft
CFLAGS := $(ARCH) -std=c11 -Os -g -fsingle-precision-constant -Wdouble-promotion -Werror=double-promotion \
          -Wall -Wextra -ffunction-sections -fdata-sections -fno-common \
          -DNN_FIXED=$(NN_FIXED) -I$(FW_DIR)/src -I$(GEN) $(PREFIX_MAPS) $(EXTRA_CFLAGS)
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
ELF := $(BUILD)/$(TARGET).elf
GEN_HDRS := $(wildcard $(GEN)/*.h)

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
BUILD_DEPS := $(FLAGS_STAMP) $(MAKEFILE_LIST)

.PHONY: all size clean
all: $(ELF)

$(ELF): $(OBJS) $(FW_DIR)/linker.ld $(BUILD_DEPS)
	$(CC) $(LDFLAGS) -o $@ $(OBJS) $(LDLIBS)

$(OBJ_DIR)/%.o: $(FW_DIR)/src/%.c $(wildcard $(FW_DIR)/src/*.h) $(GEN_HDRS) $(BUILD_DEPS) | $(OBJ_DIR)
	$(CC) $(CWD_MAP) $(CFLAGS) -c -o $@ $<

$(OBJ_DIR)/nn_f32.o $(OBJ_DIR)/nn_q15.o: CFLAGS += $(NN_CFLAGS)

$(OBJ_DIR)/ekf_model.o: $(GEN)/ekf_model.c $(GEN_HDRS) $(BUILD_DEPS) | $(OBJ_DIR)
	$(CC) $(CWD_MAP) $(GEN_CFLAGS) -c -o $@ $<

$(OBJ_DIR):
	mkdir -p $@

size: $(ELF)
	$(SIZE) -A $(ELF)

clean:
	rm -rf $(OBJ_DIR) $(ELF)

# ambalance — the two set-up commands are `make demo` and `make test`.
PY     ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
export NUMBA_CACHE_DIR ?= $(CURDIR)/.numba-cache

.PHONY: all venv demo test test-fast bench soak clean install-service install-tools verify-service cli-docs firmware-host firmware firmware-tools qemu-smoke

all: test

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,plot,can-udp,sweep]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m daemon.demo

# two parts: the tests not marked realtime over TEST_WORKERS xdist workers (CPU-bound, no wall
# clock: the 2 cores in parallel), then the realtime ones (wall-clock 2 kHz beside a busy
# process per core, pty/CAN, QEMU) in one process, one at a time; both run whatever the first
# gave, each prints its slowest 30 (pyproject addopts), the exit status is the worse of the two
TEST_WORKERS ?= 2
test: $(STAMP) firmware-host firmware-tools
	@rc=0; \
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m "not realtime" || rc=$$?; \
	$(BIN)/python -m pytest -q -p no:xdist -m realtime || { r=$$?; [ $$rc -ne 0 ] || rc=$$r; }; \
	exit $$rc

# while developing: the suite without the tests marked realtime (wall-clock 2 kHz, pty/CAN,
# QEMU) or slow (closed-loop runs of seconds); the markers are declared in pyproject.toml
test-fast: $(STAMP) firmware-host firmware-tools
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) -m "not realtime and not slow"

# --- firmware/ (docs/firmware.md) ----------------------------------------------------------------
# the C core as a shared library for amb-hil serve --board c and the conformance tests (system cc),
# and the fuzz harness (ASan/UBSan) its tests run: built here once, not by two xdist workers at once
firmware-host:
	$(MAKE) -s -C firmware host fuzz

# the cross toolchain and QEMU from the OS packages (CI: a fresh Debian machine, as root);
# nothing is installed when both are already there
FIRMWARE_TOOLS := gcc-arm-none-eabi qemu-system-arm
firmware-tools:
	@if command -v arm-none-eabi-gcc >/dev/null && command -v qemu-system-arm >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "firmware-tools: apt-get install $(FIRMWARE_TOOLS)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(FIRMWARE_TOOLS) >/dev/null; \
	else echo "firmware-tools: arm-none-eabi-gcc or qemu-system-arm missing; install $(FIRMWARE_TOOLS) (apt-get, as root)" >&2; exit 1; fi

# the QEMU smoke test and the instruction count per sample on the emulated M4F (also in make test)
qemu-smoke: $(STAMP) firmware-host firmware-tools
	$(BIN)/python -m pytest -q tests/e2e/test_firmware_qemu.py

# the STM32G474 image (.elf, .bin, sizes, cycle budget per sample)
firmware: firmware-tools
	$(MAKE) -s -C firmware firmware

bench: $(STAMP)
	$(BIN)/python -m bench.run

# 30 min on the HIL bench (pty, real time, 2 kHz), a fault every minute -> bench/SOAK.md
# (not part of `make test`); shorter: make soak SOAK_MINUTES=2
SOAK_MINUTES ?= 30
soak: $(STAMP)
	$(BIN)/python -m bench.soak --minutes $(SOAK_MINUTES)

clean:
	rm -rf $(VENV) .numba-cache build *.egg-info .pytest_cache firmware/build

# man pages and shell completions (share/), generated from the three parsers and checked in
# (tests/unit/daemon/test_cli_docs.py fails when they are stale); shtab comes with the dev extra
cli-docs: $(STAMP)
	$(BIN)/python tools/gen_cli_docs.py --write

# --- the systemd service (docs/service.md); run as root: sudo make install-service -----------
# CONFIG: the example copied to /etc/ambd/ambd.yaml if that does not exist yet (never
# overwritten): systemd/ambd-sim.yaml (no hardware), ambd-serial.yaml or ambd-can.yaml.
SERVICE_PREFIX ?= /opt/ambalance
SERVICE_VENV   := $(SERVICE_PREFIX)/venv
UNITDIR        ?= /etc/systemd/system
SYSUSERSDIR    ?= /usr/lib/sysusers.d
TMPFILESDIR    ?= /usr/lib/tmpfiles.d
CONFIG         ?= systemd/ambd-sim.yaml
# the operator's tools: ambd, ambctl, amb-hil linked onto the PATH, their man pages and shell
# completions (from share/)
BINDIR         ?= /usr/local/bin
MANDIR         ?= /usr/local/share/man
BASHCOMPDIR    ?= /usr/local/share/bash-completion/completions
ZSHCOMPDIR     ?= /usr/local/share/zsh/site-functions
TOOLS          := ambd ambctl amb-hil
# The service's Python must be readable by user ambd and outside /root and /home
# (ProtectHome=yes hides them): a system Python, not a pyenv/conda one in a home directory.
SERVICE_PY     ?= /usr/bin/python3
SYSTEMD_UP     := test -d /run/systemd/system

.PHONY: uninstall-service

install-service:
	@test "$$(id -u)" = 0 || { echo "install-service: must run as root (sudo make install-service)" >&2; exit 1; }
	@test -f "$(CONFIG)" || { echo "install-service: CONFIG=$(CONFIG): no such file; expected one of systemd/ambd-*.yaml" >&2; exit 1; }
	@$(MAKE) --no-print-directory install-tools
	install -D -m 0644 systemd/ambd.sysusers.conf $(SYSUSERSDIR)/ambd.conf
	install -D -m 0644 systemd/ambd.tmpfiles.conf $(TMPFILESDIR)/ambd.conf
	systemd-sysusers ambd.conf
	systemd-tmpfiles --create ambd.conf
	@if [ -e /etc/ambd/ambd.yaml ]; then echo "install-service: keeping the existing /etc/ambd/ambd.yaml"; \
	else install -m 0640 -o root -g ambd $(CONFIG) /etc/ambd/ambd.yaml && echo "install-service: /etc/ambd/ambd.yaml from $(CONFIG)"; fi
	cd / && $(SERVICE_VENV)/bin/python -m daemon.config /etc/ambd/ambd.yaml > /dev/null
	install -D -m 0644 docs/service.md $(SERVICE_PREFIX)/share/doc/service.md
	install -D -m 0644 systemd/ambd.service $(UNITDIR)/ambd.service
	@if $(SYSTEMD_UP); then systemctl daemon-reload && echo "install-service: done; start with: systemctl enable --now ambd"; \
	else echo "install-service: systemd is not running here; on the target run: systemctl daemon-reload && systemctl enable --now ambd"; fi

# The package in its own venv (with the plot extra, for `ambctl plot`), world-readable, its
# three console scripts linked into BINDIR, man pages and completions.  Part of install-service;
# on its own it needs only write access to the directories (the tests install into a scratch tree).
install-tools:
	@real=$$(readlink -f "$$(command -v $(SERVICE_PY))") && case "$$real" in /root/*|/home/*|/run/user/*|"") \
	  echo "install-service: SERVICE_PY=$(SERVICE_PY) is '$$real', hidden from the service by ProtectHome=yes; expected a system python3 >= 3.11 (e.g. SERVICE_PY=/usr/bin/python3)" >&2; exit 1;; esac
	@$(SERVICE_PY) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "install-service: SERVICE_PY=$(SERVICE_PY) is older than Python 3.11" >&2; exit 1; }
	@if [ -e $(SERVICE_VENV)/bin/python ] && case "$$(readlink -f $(SERVICE_VENV)/bin/python)" in /root/*|/home/*) true;; *) false;; esac; then \
	  echo "install-service: recreating $(SERVICE_VENV) (its Python was under a home directory)"; rm -rf $(SERVICE_VENV); fi
	umask 022 && $(SERVICE_PY) -m venv $(SERVICE_VENV)
	umask 022 && $(SERVICE_VENV)/bin/python -m pip install -q --upgrade pip
	umask 022 && $(SERVICE_VENV)/bin/python -m pip install -q --upgrade '.[can-udp,plot]'
	chmod -R go+rX,go-w $(SERVICE_PREFIX)
	install -d -m 0755 $(BINDIR)
	for p in $(TOOLS); do ln -sfn $(SERVICE_VENV)/bin/$$p $(BINDIR)/$$p; done
	install -d -m 0755 $(MANDIR)/man1 $(BASHCOMPDIR) $(ZSHCOMPDIR)
	install -m 0644 share/man/man1/ambd.1 share/man/man1/ambctl.1 share/man/man1/amb-hil.1 $(MANDIR)/man1/
	install -m 0644 share/bash-completion/completions/ambd share/bash-completion/completions/ambctl \
	  share/bash-completion/completions/amb-hil $(BASHCOMPDIR)/
	install -m 0644 share/zsh/site-functions/_ambd share/zsh/site-functions/_ambctl \
	  share/zsh/site-functions/_amb-hil $(ZSHCOMPDIR)/
	@echo "install-tools: $(TOOLS) in $(BINDIR) (-> $(SERVICE_VENV)/bin), man pages in $(MANDIR)/man1, completions for bash and zsh"

# systemd-analyze verify on the unit from the checkout, before anything is installed: a copy
# whose ExecStart points at an executable that exists (the real one is only there after
# install-service); fails on any line verify prints (it exits 0 on many invalid values)
SERVICE_UNIT ?= systemd/ambd.service
verify-service:
	@command -v systemd-analyze >/dev/null || { echo "verify-service: systemd-analyze is not installed (Debian: apt-get install systemd)" >&2; exit 1; }
	@grep -q '^ExecStart=$(SERVICE_VENV)/bin/ambd ' $(SERVICE_UNIT) || { echo "verify-service: $(SERVICE_UNIT): expected ExecStart=$(SERVICE_VENV)/bin/ambd ..." >&2; exit 1; }
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	  printf '#!/bin/sh\nexit 0\n' > "$$tmp/ambd" && chmod 0755 "$$tmp/ambd" && \
	  sed 's|^ExecStart=$(SERVICE_VENV)/bin/ambd |ExecStart='"$$tmp"'/ambd |' $(SERVICE_UNIT) > "$$tmp/ambd.service" && \
	  out=$$(SYSTEMD_PAGER= SYSTEMD_COLORS=0 systemd-analyze verify --man=no "$$tmp/ambd.service" 2>&1); rc=$$?; \
	  if [ $$rc -ne 0 ] || [ -n "$$out" ]; then printf '%s\n' "$$out" | sed "s|$$tmp/||g" >&2; \
	    echo "verify-service: $(SERVICE_UNIT): systemd-analyze verify exit $$rc, $$(printf '%s' "$$out" | grep -c .) line(s)" >&2; exit 1; fi; \
	  echo "verify-service: $(SERVICE_UNIT): systemd-analyze verify clean"

# Keeps /etc/ambd (config), /var/lib/ambd and /var/log/ambd (recordings) and the ambd user.
uninstall-service:
	@test "$$(id -u)" = 0 || { echo "uninstall-service: must run as root" >&2; exit 1; }
	-@if $(SYSTEMD_UP); then systemctl disable --now ambd.service; fi
	rm -f $(UNITDIR)/ambd.service $(SYSUSERSDIR)/ambd.conf $(TMPFILESDIR)/ambd.conf
	for p in $(TOOLS); do if [ "$$(readlink $(BINDIR)/$$p)" = "$(SERVICE_VENV)/bin/$$p" ]; then rm -f $(BINDIR)/$$p; fi; \
	  rm -f $(MANDIR)/man1/$$p.1 $(BASHCOMPDIR)/$$p $(ZSHCOMPDIR)/_$$p; done
	rm -rf $(SERVICE_PREFIX) /var/cache/ambd
	-@if $(SYSTEMD_UP); then systemctl daemon-reload; fi
	@echo "uninstall-service: kept /etc/ambd, /var/lib/ambd, /var/log/ambd and user ambd (remove by hand: userdel ambd)"

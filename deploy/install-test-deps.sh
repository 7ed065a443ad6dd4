#!/bin/sh
# Test dependencies outside PyPI: Debian's headless browser for the monitor page test
# (tests/test_monitor.py drives /usr/bin/chromium through /usr/bin/chromedriver).
# Idempotent: does nothing when both are installed. Needs root (apt-get); run from `make test`.
set -eu
if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
    exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
    echo "install-test-deps: chromium is missing; run as root: apt-get install -y chromium chromium-driver" >&2
    exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq chromium chromium-driver

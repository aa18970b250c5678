# Hosted CI: the project's own entry point (.ci/run: install, then the whole pytest suite, the slow
# packaging test included), then, where the runner's kernel has the vcan module, the SocketCAN tests
# that skip on machines without AF_CAN (the development VMs): master and simulated drives on vcan0,
# and simdrive and the daemon as two processes on vcan0 (tests/test_vcan_daemon.py).
name: ci
on:
  push:
  pull_request:
jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: vcan0, if the kernel can have it
        run: |
          sudo apt-get install -y --no-install-recommends "linux-modules-extra-$(uname -r)" || true
          if sudo modprobe vcan; then
            sudo ip link add dev vcan0 type vcan
            sudo ip link set vcan0 up
            echo "VCAN=1" >> "$GITHUB_ENV"
          else
            echo "::notice::no vcan module on this runner: the SocketCAN tests skip"
          fi
      - name: .ci/run
        run: bash .ci/run
      - name: SocketCAN tests on vcan0 (must run, not skip)
        if: env.VCAN == '1'
        run: |
          .venv/bin/python -m pytest -rs tests/test_fieldbus_socketcan.py tests/test_vcan_daemon.py | tee vcan.txt
          ! grep -q SKIPPED vcan.txt

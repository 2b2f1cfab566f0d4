"""The Arduino sketch itself, compiled for the host against a small Arduino stand-in (a fake
clock, pins and Serial), driven through the protocol of docs/design.md. Skipped without a C++
compiler."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

SKETCH = Path(__file__).resolve().parents[2] / "resources/firmware/btfcap_shutter"

ARDUINO_STANDIN = r"""
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#define F(x) (x)
#define LED_BUILTIN 13
#define HIGH 1
#define LOW 0
#define OUTPUT 1
static unsigned long fake_ms = 0;
unsigned long millis() { return fake_ms; }
static int pins[32];
void pinMode(int, int) {}
void digitalWrite(int p, int v) { pins[p] = v; }
struct FakeSerial {
  std::string in;
  void begin(long) {}
  int available() { return (int)in.size(); }
  int read() { if (in.empty()) return -1; int c = (unsigned char)in[0]; in.erase(0, 1); return c; }
  void print(const char *s) { fputs(s, stdout); }
  void print(char c) { fputc(c, stdout); }
  void print(long v) { printf("%ld", v); }
  void println(const char *s) { printf("%s\r\n", s); }
  void println(long v) { printf("%ld\r\n", v); }
};
FakeSerial Serial;
"""

HARNESS = r"""
#include "btfcap_shutter.ino"
// stdin script: "> LINE" sends a line, "t MS" lets MS milliseconds pass, "p" prints the pins
int main() {
  setup();
  char buf[256];
  while (fgets(buf, sizeof buf, stdin)) {
    if (buf[0] == 't') {
      unsigned long dt = strtoul(buf + 2, nullptr, 10);
      for (unsigned long i = 0; i < dt; i++) { fake_ms++; loop(); }
    } else if (buf[0] == '>') {
      Serial.in += std::string(buf + 2);
      loop();
    } else if (buf[0] == 'p') {
      printf("PINS shutter=%d focus=%d\r\n", pins[2], pins[3]);
    }
    fflush(stdout);
  }
  return 0;
}
"""


pytestmark = pytest.mark.slow  # builds the sketch with the host's C++ compiler


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    cxx = shutil.which("g++") or shutil.which("clang++")
    if cxx is None:
        pytest.skip("no C++ compiler to build the sketch for the host")
    d = tmp_path_factory.mktemp("fw")
    (d / "arduino_standin.h").write_text(ARDUINO_STANDIN)
    (d / "harness.cpp").write_text(HARNESS)
    exe = d / "btfcap_shutter_host"
    res = subprocess.run(
        [cxx, "-std=c++17", "-Wall", "-Werror", "-Wno-unused-function", "-include",
         str(d / "arduino_standin.h"), "-I", str(SKETCH), "-x", "c++", str(d / "harness.cpp"),
         "-o", str(exe)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr

    def run(script: str) -> list[str]:
        raw = subprocess.run([str(exe)], input=script.encode(), capture_output=True,
                             timeout=30, check=True).stdout  # fmt: skip
        out = raw.decode("ascii")
        assert out.count("\r\n") == out.count("\n")  # Serial.println ends lines with CR LF
        return [line for line in out.split("\r\n") if line]

    return run


def test_sketch_answers_the_design_protocol(firmware):
    out = firmware(
        "> PING\n> STATUS\n> HELLO\n> FIRE x 100\n> FIRE 7 0\n> FIRE 3 100000\n"
        "> FIRE 8 200\np\nt 60\np\n> STATUS\n> FIRE 9 10\nt 150\np\nt 60\np\n> STATUS\n"
    )
    assert out == [
        "PONG btfcap-shutter 1.0",
        "READY",
        "ERR - unknown",
        "ERR - bad-arguments",
        "ERR 7 press-out-of-range",
        "ERR 3 press-out-of-range",
        "PINS shutter=0 focus=1",  # focus closes first ...
        "PINS shutter=1 focus=1",  # ... then the shutter, 50 ms later
        "BUSY",  # answered while the press is held: the loop never blocks
        "ERR 9 busy",
        "PINS shutter=1 focus=1",  # still pressing 200 ms
        "FIRED 8",
        "PINS shutter=0 focus=0",
        "READY",
    ]


def test_sketch_handles_crlf_and_overlong_lines(firmware):
    out = firmware("> PING\r\n> " + "X" * 100 + "\n> STATUS\n")
    assert out == ["PONG btfcap-shutter 1.0", "ERR - unknown", "READY"]

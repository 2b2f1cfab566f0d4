// btfcap_shutter: a serial shutter release for btfcap (DESIGN.md "Serial shutter protocol").
//
// Board: any Arduino-class board with a USB serial port (Uno, Nano, Pro Micro, ...).
// Wiring: see WIRING.md. SHUTTER_PIN drives the LED of an opto-coupler whose transistor shorts
// the camera's remote-port shutter contact to ground; FOCUS_PIN does the same for the focus
// (half-press) contact. The camera never sees the board's voltage.
//
// Protocol: 115200 8N1, ASCII lines ending in '\n' ('\r' is ignored).
//   PING                  -> PONG btfcap-shutter <version>
//   FIRE <seq> <press_ms> -> closes the shutter for press_ms (focus first, FOCUS_LEAD_MS before),
//                            then FIRED <seq>;  a failure answers ERR <seq> <reason>
//   STATUS                -> READY or BUSY
//   anything else         -> ERR - unknown
// The loop never blocks: STATUS is answered while a press is held, and a FIRE during a press
// answers ERR <seq> busy. rig/firmware_emulator.py implements the same state machine for tests;
// keep the two in step.

// The protocol version PONG reports, MAJOR.MINOR: raise the major with any change a host must
// know of (btfcap refuses a board of another major at connect), the minor for anything else.
// rig/serial/command.py (PROTOCOL_VERSION) and rig/firmware_emulator.py (VERSION) say the same.
#define BTFCAP_VERSION "1.0"

const uint8_t SHUTTER_PIN = 2;
const uint8_t FOCUS_PIN = 3;
const uint8_t LED_PIN = LED_BUILTIN;
const unsigned long FOCUS_LEAD_MS = 50;   // focus closes this long before the shutter
const unsigned long MAX_PRESS_MS = 30000; // longer presses are refused (bulb beyond 30 s: use a
                                          // dedicated intervalometer)
const size_t LINE_MAX = 48;

enum State { READY, FOCUSING, PRESSING };

State state = READY;
unsigned long phase_started = 0;
unsigned long press_ms = 0;
long fire_seq = 0;
char line[LINE_MAX + 1];
size_t line_len = 0;
bool line_overflow = false;

void release_all() {
  digitalWrite(SHUTTER_PIN, LOW);
  digitalWrite(FOCUS_PIN, LOW);
  digitalWrite(LED_PIN, LOW);
}

void setup() {
  pinMode(SHUTTER_PIN, OUTPUT);
  pinMode(FOCUS_PIN, OUTPUT);
  pinMode(LED_PIN, OUTPUT);
  release_all();
  Serial.begin(115200);
}

// Parses "<seq> <press_ms>" with nothing after; returns false on any junk.
bool parse_fire_args(const char *s, long *seq, long *ms) {
  char *end;
  *seq = strtol(s, &end, 10);
  if (end == s || *end != ' ') return false;
  const char *p = end + 1;
  *ms = strtol(p, &end, 10);
  if (end == p || *end != '\0') return false;
  return true;
}

// The sequence number a malformed FIRE line carries, as text ("-" if none can be read).
void print_seq_or_dash(const char *s) {
  char *end;
  long seq = strtol(s, &end, 10);
  if (end == s) Serial.print('-'); else Serial.print(seq);
}

void handle_line(const char *l) {
  if (strcmp(l, "PING") == 0) {
    Serial.println(F("PONG btfcap-shutter " BTFCAP_VERSION));
  } else if (strcmp(l, "STATUS") == 0) {
    Serial.println(state == READY ? F("READY") : F("BUSY"));
  } else if (strncmp(l, "FIRE ", 5) == 0) {
    long seq, ms;
    if (!parse_fire_args(l + 5, &seq, &ms)) {
      Serial.print(F("ERR ")); print_seq_or_dash(l + 5); Serial.println(F(" bad-arguments"));
    } else if (state != READY) {
      Serial.print(F("ERR ")); Serial.print(seq); Serial.println(F(" busy"));
    } else if (ms < 1 || (unsigned long)ms > MAX_PRESS_MS) {
      Serial.print(F("ERR ")); Serial.print(seq); Serial.println(F(" press-out-of-range"));
    } else {
      fire_seq = seq;
      press_ms = (unsigned long)ms;
      state = FOCUSING;
      phase_started = millis();
      digitalWrite(FOCUS_PIN, HIGH);
      digitalWrite(LED_PIN, HIGH);
    }
  } else {
    Serial.println(F("ERR - unknown"));
  }
}

void read_serial() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\r') continue;
    if (c == '\n') {
      line[line_len] = '\0';
      if (line_overflow) Serial.println(F("ERR - unknown"));
      else if (line_len > 0) handle_line(line);
      line_len = 0;
      line_overflow = false;
    } else if (line_len < LINE_MAX) {
      line[line_len++] = c;
    } else {
      line_overflow = true;
    }
  }
}

void run_press() {
  unsigned long now = millis();  // unsigned subtraction survives the 49-day wrap
  if (state == FOCUSING && now - phase_started >= FOCUS_LEAD_MS) {
    digitalWrite(SHUTTER_PIN, HIGH);
    state = PRESSING;
    phase_started = now;
  } else if (state == PRESSING && now - phase_started >= press_ms) {
    release_all();
    state = READY;
    Serial.print(F("FIRED "));
    Serial.println(fire_seq);
  }
}

void loop() {
  read_serial();
  run_press();
}

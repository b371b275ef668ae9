// Host unit tests of the portable core: the shared frame vectors, and the node's dispatch,
// polling routine and error codes against a scripted board (FakeIo).
// Usage: host_test VECTORS_FILE
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <map>
#include <string>
#include <vector>

#include "framing.h"
#include "node.h"

static int failures = 0, checks = 0;
#define CHECK(cond)                                                                  \
    do {                                                                             \
        ++checks;                                                                    \
        if (!(cond)) {                                                               \
            ++failures;                                                              \
            fprintf(stderr, "%s:%d: %s: check failed: %s\n", __FILE__, __LINE__, __func__, #cond); \
        }                                                                            \
    } while (0)

typedef std::vector<uint8_t> Bytes;

static Bytes unhex(const std::string& s) {
    Bytes out;
    if (s == "-") return out;
    for (size_t i = 0; i + 1 < s.size(); i += 2) out.push_back((uint8_t)strtol(s.substr(i, 2).c_str(), 0, 16));
    return out;
}

static ubs::Reject reason_code(const std::string& r) {
    if (r == "cobs") return ubs::kRejectCobs;
    if (r == "short") return ubs::kRejectShort;
    if (r == "crc") return ubs::kRejectCrc;
    if (r == "version") return ubs::kRejectVersion;
    if (r == "oversized") return ubs::kRejectOversized;
    fprintf(stderr, "unknown reason %s\n", r.c_str());
    exit(2);
}

static void test_vectors(const char* path) {
    FILE* f = fopen(path, "r");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(2);
    }
    char line[4096];
    int good = 0, bad = 0;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#' || line[0] == '\n') continue;
        char kind[16], name[64], a[8], b[8], c[1024], d[2048];
        if (sscanf(line, "good %63s %7s %7s %1023s %2047s", name, a, b, c, d) == 5) {
            Bytes body = unhex(c), wire = unhex(d);
            uint8_t out[ubs::kWireMax];
            size_t n = ubs::encode_frame((uint8_t)strtol(a, 0, 16), (uint8_t)strtol(b, 0, 16), body.data(), body.size(), out);
            CHECK(n == wire.size() && memcmp(out, wire.data(), n) == 0);
            ubs::FrameDecoder dec;
            int frames = 0;
            for (size_t i = 0; i < wire.size(); ++i) {
                if (dec.feed(wire[i])) {
                    ++frames;
                    const ubs::Frame& fr = dec.frame();
                    CHECK(fr.type == strtol(a, 0, 16) && fr.seq == strtol(b, 0, 16));
                    CHECK(fr.len == body.size() && (body.empty() || memcmp(fr.body, body.data(), fr.len) == 0));
                }
            }
            CHECK(frames == 1 && dec.rejected() == 0);
            if (frames != 1) fprintf(stderr, "  vector %s\n", name);
            ++good;
        } else if (sscanf(line, "bad %63s %15s %2047s", name, kind, d) == 3) {
            Bytes wire = unhex(d);
            ubs::FrameDecoder dec;
            int frames = 0;
            for (size_t i = 0; i < wire.size(); ++i) frames += dec.feed(wire[i]);
            CHECK(frames == 0 && dec.rejected() == 1 && dec.rejected(reason_code(kind)) == 1);
            if (dec.rejected(reason_code(kind)) != 1) fprintf(stderr, "  vector %s (want %s)\n", name, kind);
            ++bad;
        }
    }
    fclose(f);
    CHECK(good >= 5 && bad >= 5);
}

static void test_crc_check_value() { CHECK(ubs::crc16((const uint8_t*)"123456789", 9) == 0x29B1); }

static void test_resync_after_garbage() {
    ubs::FrameDecoder dec;
    uint8_t wire[ubs::kWireMax];
    srand(7);
    for (int i = 0; i < 5000; ++i) dec.feed((uint8_t)rand());
    dec.feed(0);
    size_t n = ubs::encode_frame(UBS_MSG_HELLO, 42, 0, 0, wire);
    int frames = 0;
    for (size_t i = 0; i < n; ++i) frames += dec.feed(wire[i]);
    CHECK(frames == 1 && dec.frame().seq == 42);
    CHECK(dec.rejected() > 0);
}

// --- a scripted board -----------------------------------------------------
struct FakeIo : ubs::Io {
    std::map<int, std::string> attached;  // pin -> "ultrasonic" | "servo" | "analog"
    std::map<int, uint32_t> echo_us;
    std::map<int, uint16_t> adc;
    std::map<int, uint16_t> servo_us;
    std::map<int, bool> pullup;
    Bytes sent;
    uint32_t now = 0;
    void pin_output(uint8_t) override {}
    void pin_input(uint8_t p, bool pu) override { pullup[p] = pu; }
    void write_pin(uint8_t, bool) override {}
    bool read_pin(uint8_t p) override { return attached[p] == "servo" ? false : pullup[p]; }
    uint16_t analog(uint8_t p) override { return attached[p] == "analog" ? adc[p] : (pullup[p] ? 1023 : 0); }
    uint32_t pulse_in(uint8_t p, bool, uint32_t) override { return attached[p] == "ultrasonic" ? echo_us[p] : 0; }
    bool wait_for(uint8_t p, bool level, uint32_t) override {
        return attached[p] == "ultrasonic" && echo_us[p] ? true : !level;
    }
    void delay_us(uint16_t) override {}
    uint32_t millis() override { return now; }
    void servo(uint8_t p, uint16_t us) override { servo_us[p] = us; }
    void send(const uint8_t* d, uint8_t n) override { sent.insert(sent.end(), d, d + n); }
    void uid(uint8_t* out) override {
        for (unsigned i = 0; i < UBS_UID_LEN; ++i) out[i] = (uint8_t)(0xA0 + i);
    }
    std::vector<ubs::Frame> frames() {
        ubs::FrameDecoder dec;
        std::vector<ubs::Frame> out;
        for (size_t i = 0; i < sent.size(); ++i)
            if (dec.feed(sent[i])) out.push_back(dec.frame());
        sent.clear();
        return out;
    }
};

static const ubs::BoardDesc kUno = {UBS_BOARD_UNO, 4, 13, 14, 19, 2};

static std::vector<ubs::Frame> request(ubs::Node& node, FakeIo& io, uint8_t type, uint8_t seq, Bytes body) {
    uint8_t wire[ubs::kWireMax];
    size_t n = ubs::encode_frame(type, seq, body.data(), body.size(), wire);
    for (size_t i = 0; i < n; ++i) node.feed(wire[i]);
    return io.frames();
}

static int32_t i32(const uint8_t* p) { return (int32_t)(p[0] | (p[1] << 8) | (p[2] << 16) | ((uint32_t)p[3] << 24)); }

static void test_boot_announces_and_scans() {
    FakeIo io;
    io.attached[7] = "ultrasonic";
    io.echo_us[7] = 5831;  // 1.000 m
    io.attached[9] = "servo";
    io.attached[15] = "analog";
    io.adc[15] = 80;
    ubs::Node node(io, kUno);
    ubs::Assignment a[] = {{15, UBS_KIND_INFRARED}, {16, UBS_KIND_SONAR}};
    node.begin(a, 2);
    std::vector<ubs::Frame> out = io.frames();
    CHECK(out.size() == 2);
    CHECK(out[0].type == UBS_MSG_BOOT && out[0].body[0] == UBS_BOARD_UNO && out[0].body[5] == 0xA0);
    CHECK(out[1].type == UBS_MSG_SCAN_REPORT && out[1].body[0] == UBS_REASON_BOOT);
    // 7 ultrasonic ok, 9 servo ok, 15 infrared ok (assigned), 16 sonar absent (assigned, not found)
    CHECK(out[1].body[1] == 4);
    const uint8_t want[] = {7, UBS_KIND_ULTRASONIC, UBS_STATE_OK, 9, UBS_KIND_SERVO, UBS_STATE_OK,
                            15, UBS_KIND_INFRARED, UBS_STATE_OK, 16, UBS_KIND_SONAR, UBS_STATE_ABSENT};
    CHECK(out[1].len == 2 + sizeof want && memcmp(out[1].body + 2, want, sizeof want) == 0);
}

static void test_hal_operations_and_error_codes() {
    FakeIo io;
    io.attached[7] = "ultrasonic";
    io.echo_us[7] = 5831;
    io.attached[9] = "servo";
    ubs::Node node(io, kUno);
    node.begin(0, 0);
    io.frames();
    std::vector<ubs::Frame> r = request(node, io, UBS_MSG_READ, 1, Bytes{7});
    CHECK(r.size() == 1 && r[0].type == UBS_MSG_ERROR && r[0].seq == 1 && r[0].body[0] == UBS_ERR_NOT_OPEN);
    r = request(node, io, UBS_MSG_OPEN, 2, Bytes{7});
    CHECK(r.size() == 1 && r[0].type == UBS_MSG_OK && r[0].seq == 2);
    r = request(node, io, UBS_MSG_READ, 3, Bytes{7});
    CHECK(r.size() == 1 && r[0].type == UBS_MSG_OK && r[0].len == 5 && i32(r[0].body + 1) == 1000);
    r = request(node, io, UBS_MSG_WRITE, 4, Bytes{7, 90, 0, 0, 0});
    CHECK(r.size() == 1 && r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_READ_ONLY);
    // the echo stops: the read fails with NO_ECHO and a DEVICE_ERROR report goes out once
    io.echo_us[7] = 0;
    r = request(node, io, UBS_MSG_READ, 5, Bytes{7});
    CHECK(r.size() == 2 && r[0].type == UBS_MSG_DEVICE_ERROR && r[0].body[0] == 7 && r[0].body[2] == UBS_ERR_NO_ECHO);
    CHECK(r[1].type == UBS_MSG_ERROR && r[1].seq == 5 && r[1].body[0] == UBS_ERR_NO_ECHO);
    r = request(node, io, UBS_MSG_READ, 6, Bytes{7});
    CHECK(r.size() == 1 && r[0].type == UBS_MSG_ERROR);
    // it comes back: the read works and a CHANGE scan report says so
    io.echo_us[7] = 2916;
    r = request(node, io, UBS_MSG_READ, 7, Bytes{7});
    CHECK(r.size() == 2 && r[0].type == UBS_MSG_SCAN_REPORT && r[0].body[0] == UBS_REASON_CHANGE);
    CHECK(r[1].type == UBS_MSG_OK && i32(r[1].body + 1) == 500);
    // servo: open drives it, write moves it, range is checked, read returns the angle
    r = request(node, io, UBS_MSG_OPEN, 8, Bytes{9});
    CHECK(io.servo_us[9] == 1500);
    r = request(node, io, UBS_MSG_WRITE, 9, Bytes{9, 180, 0, 0, 0});
    CHECK(r[0].type == UBS_MSG_OK && io.servo_us[9] == 2400);
    r = request(node, io, UBS_MSG_WRITE, 10, Bytes{9, 181, 0, 0, 0});
    CHECK(r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_RANGE);
    r = request(node, io, UBS_MSG_READ, 11, Bytes{9});
    CHECK(r[0].type == UBS_MSG_OK && i32(r[0].body + 1) == 180);
    r = request(node, io, UBS_MSG_CLOSE, 12, Bytes{9});
    CHECK(r[0].type == UBS_MSG_OK && io.servo_us[9] == 0);
    // pins and requests that do not exist
    r = request(node, io, UBS_MSG_OPEN, 13, Bytes{1});
    CHECK(r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_BAD_PIN);
    r = request(node, io, UBS_MSG_OPEN, 14, Bytes{5});
    CHECK(r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_NO_DEVICE);
    r = request(node, io, 0x3E, 15, Bytes{});
    CHECK(r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_UNKNOWN_MSG && r[0].body[1] == 0x3E);
    r = request(node, io, UBS_MSG_READ, 16, Bytes{7, 7});
    CHECK(r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_BAD_LENGTH);
    // attributes: assign a kind, refuse a digital kind on an analog pin, board counters
    r = request(node, io, UBS_MSG_SET_ATTR, 17, Bytes{14, UBS_ATTR_KIND, UBS_KIND_SERVO, 0, 0, 0});
    CHECK(r[0].type == UBS_MSG_ERROR && r[0].body[0] == UBS_ERR_BAD_KIND);
    r = request(node, io, UBS_MSG_SET_ATTR, 18, Bytes{14, UBS_ATTR_KIND, UBS_KIND_INFRARED, 0, 0, 0});
    CHECK(r[0].type == UBS_MSG_OK);
    r = request(node, io, UBS_MSG_GET_ATTR, 19, Bytes{UBS_BOARD_PIN, UBS_ATTR_RX_FRAMES});
    CHECK(r[0].type == UBS_MSG_OK && i32(r[0].body + 2) == 19);
    r = request(node, io, UBS_MSG_PING, 20, Bytes{1, 0, 2});
    CHECK(r[0].type == UBS_MSG_OK && r[0].len == 3 && r[0].body[1] == 0);
}

static void test_button_scan_waits_for_debounce_and_lock() {
    FakeIo io;
    ubs::Node node(io, kUno);
    node.begin(0, 0);
    io.frames();
    io.attached[16] = "analog";
    io.adc[16] = 120;
    node.on_scan_pin_change(io.now);
    node.poll();
    CHECK(io.frames().empty());  // the button is still bouncing
    request(node, io, UBS_MSG_LOCK, 1, Bytes{1});
    io.now += 100;
    node.poll();
    CHECK(io.frames().empty());  // locked: the scan waits
    request(node, io, UBS_MSG_LOCK, 2, Bytes{0});
    node.poll();
    std::vector<ubs::Frame> r = io.frames();
    CHECK(r.size() == 1 && r[0].type == UBS_MSG_SCAN_REPORT && r[0].body[0] == UBS_REASON_BUTTON);
    CHECK(r[0].body[1] == 1 && r[0].body[2] == 16 && r[0].body[3] == UBS_KIND_SONAR);
    node.poll();
    CHECK(io.frames().empty());  // one press, one scan
}

static void test_conversions() {
    CHECK(ubs::echo_us_to_mm(5831) == 1000);
    CHECK(ubs::angle_to_us(0) == 544 && ubs::angle_to_us(180) == 2400);
    CHECK(ubs::us_to_angle(ubs::angle_to_us(90)) == 90);
}

int main(int argc, char** argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: %s VECTORS_FILE\n", argv[0]);
        return 2;
    }
    test_crc_check_value();
    test_vectors(argv[1]);
    test_resync_after_garbage();
    test_boot_announces_and_scans();
    test_hal_operations_and_error_codes();
    test_button_scan_waits_for_debounce_and_lock();
    test_conversions();
    printf("%d passed, %d failed\n", checks - failures, failures);
    return failures ? 1 : 0;
}

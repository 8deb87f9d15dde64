/*
 * ecopilot UDP datagram format v1 in C: what a simulator plug-in needs (C99, no dependencies
 * for the codec; POSIX sockets for the "exchange" mode only).
 *
 * Layout (little-endian, whatever the host):
 *   0  char[4]  magic "ECPL"
 *   4  uint16   version 1
 *   6  uint16   direction: 0 simulator -> adapter, 1 adapter -> simulator
 *   8  uint64   sequence (+1 per datagram, starts at 1; a restarted simulator starts at 1 again)
 *   16 uint32   channel count N
 *   20 uint32   reserved 0
 *   24 float64  N values, in the order of deploy/udp_channels.toml
 *
 * The plug-in sends [sim_to_adapter] channels each step (ecpl_encode) and applies the torque of
 * the last valid [adapter_to_sim] datagram (ecpl_decode) to the steering column, additively;
 * it applies 0 when no valid datagram came for 50-100 ms (its own watchdog, see
 * services/labsim for a complete stand-in in Python).
 *
 * Build:  cc -std=c99 -O2 -Wall -o udp_example deploy/udp_example.c
 * Modes (used by tests/test_labsim_c_example.py):
 *   udp_example encode SEQ V1 V2 ...       print the hex of a direction-0 datagram
 *   udp_example decode N HEX               decode a direction-1 datagram of N channels:
 *                                          prints "seq=S v0 v1 ..." (%.17g) or "error=CODE"
 *   udp_example exchange HOST PORT SEQ V1 V2 ...   send one direction-0 datagram to the adapter,
 *                                          wait up to 2 s for one reply, print it as decode does
 */
#define _POSIX_C_SOURCE 200112L
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define ECPL_HEADER 24
#define ECPL_VERSION 1
#define ECPL_SIM_TO_ADAPTER 0
#define ECPL_ADAPTER_TO_SIM 1

enum { ECPL_OK = 0, ECPL_SHORT = -1, ECPL_MAGIC = -2, ECPL_BAD_VERSION = -3, ECPL_DIRECTION = -4,
       ECPL_COUNT = -5, ECPL_LENGTH = -6, ECPL_NON_FINITE = -7, ECPL_CAPACITY = -8 };

static void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static void put_u32(uint8_t *p, uint32_t v) { for (int i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i)); }
static void put_u64(uint8_t *p, uint64_t v) { for (int i = 0; i < 8; i++) p[i] = (uint8_t)(v >> (8 * i)); }
static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get_u32(const uint8_t *p) { uint32_t v = 0; for (int i = 3; i >= 0; i--) v = (v << 8) | p[i]; return v; }
static uint64_t get_u64(const uint8_t *p) { uint64_t v = 0; for (int i = 7; i >= 0; i--) v = (v << 8) | p[i]; return v; }

static void put_f64(uint8_t *p, double d) { uint64_t v; memcpy(&v, &d, 8); put_u64(p, v); }
static double get_f64(const uint8_t *p) { uint64_t v = get_u64(p); double d; memcpy(&d, &v, 8); return d; }
static int finite_f64(double d) { return d == d && d - d == 0.0; }   /* not NaN, not +-inf */

/* Encode a simulator -> adapter datagram into buf (capacity cap bytes); returns its length or
 * ECPL_CAPACITY. values are the channel values in channel-map order (raw simulator units). */
long ecpl_encode(uint8_t *buf, size_t cap, uint64_t seq, const double *values, uint32_t n)
{
    size_t len = ECPL_HEADER + 8 * (size_t)n;
    if (len > cap) return ECPL_CAPACITY;
    memcpy(buf, "ECPL", 4);
    put_u16(buf + 4, ECPL_VERSION);
    put_u16(buf + 6, ECPL_SIM_TO_ADAPTER);
    put_u64(buf + 8, seq);
    put_u32(buf + 16, n);
    put_u32(buf + 20, 0);
    for (uint32_t i = 0; i < n; i++) put_f64(buf + ECPL_HEADER + 8 * i, values[i]);
    return (long)len;
}

/* Decode an adapter -> simulator datagram of exactly n channels. Returns ECPL_OK and fills
 * *seq and values[0..n-1], or a negative ECPL_* code (the datagram must then be ignored). */
int ecpl_decode(const uint8_t *buf, size_t len, uint32_t n, uint64_t *seq, double *values)
{
    if (len < ECPL_HEADER) return ECPL_SHORT;
    if (memcmp(buf, "ECPL", 4) != 0) return ECPL_MAGIC;
    if (get_u16(buf + 4) != ECPL_VERSION) return ECPL_BAD_VERSION;
    if (get_u16(buf + 6) != ECPL_ADAPTER_TO_SIM) return ECPL_DIRECTION;
    if (get_u32(buf + 16) != n) return ECPL_COUNT;
    if (len != ECPL_HEADER + 8 * (size_t)n) return ECPL_LENGTH;
    for (uint32_t i = 0; i < n; i++) {
        values[i] = get_f64(buf + ECPL_HEADER + 8 * i);
        if (!finite_f64(values[i])) return ECPL_NON_FINITE;
    }
    *seq = get_u64(buf + 8);
    return ECPL_OK;
}

/* ------------------------------------------------------------------ command-line driver */
#define MAXCH 512
#define MAXBUF (ECPL_HEADER + 8 * MAXCH)

static int hexval(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static void print_decoded(const uint8_t *buf, size_t len, uint32_t n)
{
    double v[MAXCH];
    uint64_t seq = 0;
    int rc = ecpl_decode(buf, len, n, &seq, v);
    if (rc != ECPL_OK) { printf("error=%d\n", rc); return; }
    printf("seq=%llu", (unsigned long long)seq);
    for (uint32_t i = 0; i < n; i++) printf(" %.17g", v[i]);
    printf("\n");
}

static int parse_values(int argc, char **argv, double *v)
{
    if (argc > MAXCH) return -1;
    for (int i = 0; i < argc; i++) {
        char *end;
        v[i] = strtod(argv[i], &end);
        if (*end) return -1;
    }
    return argc;
}

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <unistd.h>

static int exchange(const char *host, int port, uint64_t seq, const double *v, int n)
{
    uint8_t buf[MAXBUF];
    long len = ecpl_encode(buf, sizeof buf, seq, v, (uint32_t)n);
    int s = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in to;
    memset(&to, 0, sizeof to);
    to.sin_family = AF_INET;
    to.sin_port = htons((uint16_t)port);
    if (s < 0 || len < 0 || inet_pton(AF_INET, host, &to.sin_addr) != 1) { fprintf(stderr, "bad address\n"); return 2; }
    if (sendto(s, buf, (size_t)len, 0, (struct sockaddr *)&to, sizeof to) != len) { perror("sendto"); return 2; }
    fd_set rd;
    FD_ZERO(&rd);
    FD_SET(s, &rd);
    struct timeval tv = {2, 0};
    if (select(s + 1, &rd, NULL, NULL, &tv) != 1) { printf("timeout\n"); close(s); return 1; }
    ssize_t got = recv(s, buf, sizeof buf, 0);
    close(s);
    if (got < 0) { perror("recv"); return 2; }
    /* the channel count is in the header; a plug-in knows it from its channel map */
    uint32_t count = got >= ECPL_HEADER ? get_u32(buf + 16) : 0;
    print_decoded(buf, (size_t)got, count > MAXCH ? 0 : count);
    return 0;
}

int main(int argc, char **argv)
{
    double v[MAXCH];
    uint8_t buf[MAXBUF];
    if (argc >= 3 && strcmp(argv[1], "encode") == 0) {
        int n = parse_values(argc - 3, argv + 3, v);
        if (n < 0) { fprintf(stderr, "bad value\n"); return 2; }
        long len = ecpl_encode(buf, sizeof buf, strtoull(argv[2], NULL, 10), v, (uint32_t)n);
        for (long i = 0; i < len; i++) printf("%02x", buf[i]);
        printf("\n");
        return 0;
    }
    if (argc == 4 && strcmp(argv[1], "decode") == 0) {
        const char *hex = argv[3];
        size_t hl = strlen(hex), len = hl / 2;
        if (hl % 2 || len > sizeof buf) { fprintf(stderr, "bad hex\n"); return 2; }
        for (size_t i = 0; i < len; i++) {
            int a = hexval(hex[2 * i]), b = hexval(hex[2 * i + 1]);
            if (a < 0 || b < 0) { fprintf(stderr, "bad hex\n"); return 2; }
            buf[i] = (uint8_t)(a * 16 + b);
        }
        long n = strtol(argv[2], NULL, 10);
        if (n < 0 || n > MAXCH) { fprintf(stderr, "bad channel count\n"); return 2; }
        print_decoded(buf, len, (uint32_t)n);
        return 0;
    }
    if (argc >= 5 && strcmp(argv[1], "exchange") == 0) {
        int n = parse_values(argc - 5, argv + 5, v);
        if (n < 0) { fprintf(stderr, "bad value\n"); return 2; }
        return exchange(argv[2], atoi(argv[3]), strtoull(argv[4], NULL, 10), v, n);
    }
    fprintf(stderr, "usage: %s encode SEQ V... | decode N HEX | exchange HOST PORT SEQ V...\n", argv[0]);
    return 2;
}

/* A C client for keyloc protocol v1, written from PROTOCOL.md alone.
 *
 * It builds a request header for `echo` with one buffer, a 17x13 float64 array it generates (a[i][j] = i*13+j
 * + 0.25), sends [header, buffer] over a REQ socket, and checks that the reply's buffer bytes equal what it sent
 * and that result.sha256.a is the SHA-256 of those bytes (computed here, FIPS 180-4).
 * Usage: echo_client tcp://127.0.0.1:PORT      exit 0 on success.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <zmq.h>

/* ---- SHA-256 (FIPS 180-4) ---- */
static const uint32_t K256[64] = {
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2};
#define ROR(x, n) (((x) >> (n)) | ((x) << (32 - (n))))

static void sha256_block(uint32_t h[8], const uint8_t *p) {
    uint32_t w[64], a, b, c, d, e, f, g, hh;
    for (int i = 0; i < 16; i++)
        w[i] = (uint32_t)p[4 * i] << 24 | (uint32_t)p[4 * i + 1] << 16 | (uint32_t)p[4 * i + 2] << 8 | p[4 * i + 3];
    for (int i = 16; i < 64; i++) {
        uint32_t s0 = ROR(w[i - 15], 7) ^ ROR(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = ROR(w[i - 2], 17) ^ ROR(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    a = h[0]; b = h[1]; c = h[2]; d = h[3]; e = h[4]; f = h[5]; g = h[6]; hh = h[7];
    for (int i = 0; i < 64; i++) {
        uint32_t t1 = hh + (ROR(e, 6) ^ ROR(e, 11) ^ ROR(e, 25)) + ((e & f) ^ (~e & g)) + K256[i] + w[i];
        uint32_t t2 = (ROR(a, 2) ^ ROR(a, 13) ^ ROR(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        hh = g; g = f; f = e; e = d + t1; d = c; c = b; b = a; a = t1 + t2;
    }
    h[0] += a; h[1] += b; h[2] += c; h[3] += d; h[4] += e; h[5] += f; h[6] += g; h[7] += hh;
}

static void sha256_hex(const uint8_t *data, size_t n, char out[65]) {
    uint32_t h[8] = {0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19};
    size_t full = n / 64;
    for (size_t i = 0; i < full; i++) sha256_block(h, data + 64 * i);
    uint8_t tail[128] = {0};
    size_t rem = n - 64 * full;
    memcpy(tail, data + 64 * full, rem);
    tail[rem] = 0x80;
    size_t tl = rem + 9 <= 64 ? 64 : 128;
    uint64_t bits = (uint64_t)n * 8;
    for (int i = 0; i < 8; i++) tail[tl - 1 - i] = (uint8_t)(bits >> (8 * i));
    for (size_t i = 0; i < tl; i += 64) sha256_block(h, tail + i);
    for (int i = 0; i < 8; i++) sprintf(out + 8 * i, "%08x", h[i]);
}

int main(int argc, char **argv) {
    if (argc != 2) { fprintf(stderr, "usage: %s ENDPOINT\n", argv[0]); return 2; }
    enum { H = 17, W = 13 };
    double a[H][W]; /* little-endian on x86-64 and aarch64, as the protocol requires */
    for (int i = 0; i < H; i++)
        for (int j = 0; j < W; j++) a[i][j] = i * W + j + 0.25;
    char expect[65];
    sha256_hex((const uint8_t *)a, sizeof a, expect);

    /* PROTOCOL.md, "Request": frame 0 is the UTF-8 JSON header, frames 1..n the declared buffers. */
    const char *header =
        "{\"v\":1,\"op\":\"echo\",\"id\":\"c-client-1\",\"args\":{},"
        "\"buffers\":[{\"name\":\"a\",\"dtype\":\"float64\",\"shape\":[17,13]}]}";

    void *ctx = zmq_ctx_new();
    void *s = zmq_socket(ctx, ZMQ_REQ);
    int linger = 0, timeout = 5000;
    zmq_setsockopt(s, ZMQ_LINGER, &linger, sizeof linger);
    zmq_setsockopt(s, ZMQ_RCVTIMEO, &timeout, sizeof timeout);
    if (zmq_connect(s, argv[1]) != 0) { fprintf(stderr, "connect failed\n"); return 1; }
    zmq_send(s, header, strlen(header), ZMQ_SNDMORE);
    zmq_send(s, a, sizeof a, 0);

    /* Reply: frame 0 header, frame 1 our buffer back. */
    char reply[65536];
    int n = zmq_recv(s, reply, sizeof reply - 1, 0);
    if (n < 0) { fprintf(stderr, "no reply within 5 s\n"); return 1; }
    reply[n < (int)sizeof reply - 1 ? n : (int)sizeof reply - 1] = 0;
    int more = 0; size_t ms = sizeof more;
    zmq_getsockopt(s, ZMQ_RCVMORE, &more, &ms);
    if (!more) { fprintf(stderr, "reply has no buffer frame: %s\n", reply); return 1; }
    static double back[H][W];
    int m = zmq_recv(s, back, sizeof back, 0);
    if (m != (int)sizeof a) { fprintf(stderr, "buffer is %d bytes, want %zu\n", m, sizeof a); return 1; }
    if (memcmp(back, a, sizeof a) != 0) { fprintf(stderr, "buffer bytes differ\n"); return 1; }
    if (!strstr(reply, "\"ok\":true")) { fprintf(stderr, "not ok: %s\n", reply); return 1; }
    char want[100];
    snprintf(want, sizeof want, "\"a\":\"%s\"", expect);
    if (!strstr(reply, want)) { fprintf(stderr, "sha256 %s not in reply: %s\n", expect, reply); return 1; }
    printf("echo ok: %zu bytes, sha256 %s\n", sizeof a, expect);
    zmq_close(s);
    zmq_ctx_destroy(ctx);
    return 0;
}

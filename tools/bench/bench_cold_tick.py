"""What a tick's socket calls cost on this machine, warm and after the loop's sleep (docs/benchmarks.md: where the
remaining time goes).

    python tools/bench/bench_cold_tick.py [--ticks 3000] [--no-realtime]

Builds a small C program (gcc) that does, per tick, what a compiled agent tick does in the kernel: a
``sendto`` of a 120-byte datagram on loopback to its own second socket, a ``recvmmsg`` that takes it, an
empty ``recvmmsg`` (the drain's last call when the socket is empty) and a walk over 64 KiB of memory (a
stand-in for the tick's own code and data). It runs the ticks twice: back to back (warm), then once per
1 ms period with ``clock_nanosleep`` to an absolute deadline in between (as ``rt.Ticker`` does, under
SCHED_FIFO with 1 ns timer slack unless ``--no-realtime``). The difference is the price of waking from
idle on this machine, which no change to our code removes.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

C_SOURCE = r"""
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

static long long now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * 1000000000LL + t.tv_nsec; }
static int cmp(const void *a, const void *b) { long long x = *(const long long *)a, y = *(const long long *)b; return x < y ? -1 : x > y; }
static void report(const char *mode, const char *step, long long *d, int n) {
    qsort(d, n, sizeof *d, cmp);
    printf("%-6s %-22s p50 %7.2f us  p99 %7.2f us\n", mode, step, d[n / 2] / 1e3, d[(long)n * 99 / 100] / 1e3);
}

int main(int argc, char **argv) {
    int ticks = atoi(argv[1]), realtime = atoi(argv[2]);
    if (realtime) {
        struct sched_param sp = {.sched_priority = 20};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0) perror("SCHED_FIFO (run as root, or --no-realtime)");
        prctl(PR_SET_TIMERSLACK, 1UL);
    }
    int rx = socket(AF_INET, SOCK_DGRAM, 0), tx = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in a = {0};
    a.sin_family = AF_INET; a.sin_addr.s_addr = htonl(0x7f000001); a.sin_port = 0;
    if (bind(rx, (void *)&a, sizeof a) != 0) { perror("bind"); return 1; }
    socklen_t al = sizeof a; getsockname(rx, (void *)&a, &al);
    char msg[120]; memset(msg, 7, sizeof msg);
    enum { SLOTS = 16 };
    char rows[SLOTS][2048]; struct iovec iov[SLOTS]; struct mmsghdr mm[SLOTS];
    for (int i = 0; i < SLOTS; i++) {
        iov[i].iov_base = rows[i]; iov[i].iov_len = sizeof rows[i];
        memset(&mm[i], 0, sizeof mm[i]); mm[i].msg_hdr.msg_iov = &iov[i]; mm[i].msg_hdr.msg_iovlen = 1;
    }
    size_t mem_n = 65536 / sizeof(long); long *mem = calloc(mem_n, sizeof(long)); volatile long sink = 0;
    long long *d[5]; for (int s = 0; s < 5; s++) d[s] = malloc(sizeof(long long) * ticks);
    const char *steps[5] = {"sendto", "recvmmsg (1 datagram)", "recvmmsg (empty)", "64 KiB walk", "all four"};
    for (int mode = 0; mode < 2; mode++) {
        long long deadline = now() + 1000000;
        for (int k = 0; k < ticks; k++) {
            if (mode) {
                struct timespec ts = {deadline / 1000000000LL, deadline % 1000000000LL};
                clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
                deadline += 1000000;
            }
            long long t0 = now();
            sendto(tx, msg, sizeof msg, 0, (void *)&a, sizeof a);
            long long t1 = now();
            recvmmsg(rx, mm, SLOTS, MSG_DONTWAIT, NULL);
            long long t2 = now();
            recvmmsg(rx, mm, SLOTS, MSG_DONTWAIT, NULL);
            long long t3 = now();
            long acc = 0; for (size_t i = 0; i < mem_n; i += 8) acc += mem[i]++; sink += acc;
            long long t4 = now();
            d[0][k] = t1 - t0; d[1][k] = t2 - t1; d[2][k] = t3 - t2; d[3][k] = t4 - t3; d[4][k] = t4 - t0;
        }
        for (int s = 0; s < 5; s++) report(mode ? "slept" : "warm", steps[s], d[s], ticks);
    }
    return 0;
}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--no-realtime", action="store_true", help="no SCHED_FIFO, default timer slack")
    args = ap.parse_args(argv)
    if args.ticks < 100:
        ap.error("--ticks must be >= 100")
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = os.path.join(tmp, "cold_tick.c"), os.path.join(tmp, "cold_tick")
        with open(src, "w") as f:
            f.write(C_SOURCE)
        subprocess.run(["gcc", "-O2", "-o", exe, src], check=True)
        print(f"{args.ticks} ticks back to back (warm), then {args.ticks} at 1 kHz with a sleep between "
              f"(slept), realtime {'off' if args.no_realtime else 'on'}", flush=True)
        return subprocess.run([exe, str(args.ticks), "0" if args.no_realtime else "1"]).returncode


if __name__ == "__main__":
    sys.exit(main())

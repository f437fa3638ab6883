/* stall_witness: wake on an absolute period grid, as cyclictest does, and print every wake-up later than a
 * threshold with its deadline in CLOCK_MONOTONIC nanoseconds, the clock of the rig's loop (time.monotonic_ns).
 * bench/bench_loop.py runs it beside the loop to tell a stall of the whole machine (the witness was late at
 * the same moment) from one of the loop's own.
 *
 *   stall_witness PERIOD_NS SECONDS PRIORITY LATE_NS CPU    (PRIORITY 0: SCHED_OTHER; CPU -1: not pinned)
 *
 * One witness per CPU: a VM's vCPUs are descheduled by the host one at a time, so a stall of the loop's CPU
 * shows only in the witness pinned there.
 *
 * Output: "clocks MONO_NS REALTIME_NS" (read together, to place the loop's epoch-stamped record on this clock),
 * "late DEADLINE_NS LATENESS_NS" per late wake-up, then "wakes N late M over_period K".
 * Missed deadlines are skipped (the next deadline is the first grid point after the wake-up), as cyclictest
 * and the rig's loop do, so one stall counts once.
 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <time.h>

static long long mono_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

int main(int argc, char **argv)
{
    if (argc != 6) {
        fprintf(stderr, "usage: stall_witness PERIOD_NS SECONDS PRIORITY LATE_NS CPU\n");
        return 2;
    }
    long long period = atoll(argv[1]), late_ns = atoll(argv[4]);
    double seconds = atof(argv[2]);
    int priority = atoi(argv[3]), cpu = atoi(argv[5]);
    if (period <= 0 || seconds <= 0 || late_ns < 0) {
        fprintf(stderr, "stall_witness: PERIOD_NS and SECONDS must be > 0, LATE_NS >= 0\n");
        return 2;
    }
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        if (sched_setaffinity(0, sizeof set, &set) != 0)
            perror("stall_witness: CPU affinity");
    }
    if (priority > 0) {
        struct sched_param sp = {.sched_priority = priority};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0)
            perror("stall_witness: SCHED_FIFO");
    }
    mlockall(MCL_CURRENT | MCL_FUTURE);
    struct timespec real;
    long long mono0 = mono_ns();
    clock_gettime(CLOCK_REALTIME, &real);
    printf("clocks %lld %lld\n", mono0, (long long)real.tv_sec * 1000000000LL + real.tv_nsec);
    long long start = mono_ns(), next = start + period, end = start + (long long)(seconds * 1e9);
    long wakes = 0, late = 0, over_period = 0;
    while (next < end) {
        struct timespec t = {.tv_sec = next / 1000000000LL, .tv_nsec = next % 1000000000LL};
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
        long long now = mono_ns();
        wakes++;
        if (now - next > late_ns) {
            printf("late %lld %lld\n", next, now - next);
            late++;
        }
        if (now - next > period)
            over_period++;
        next += period;
        while (next <= now)
            next += period;
    }
    printf("wakes %ld late %ld over_period %ld\n", wakes, late, over_period);
    return 0;
}

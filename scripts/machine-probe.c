// The figures that tell cloud instances of one CPU model apart (issue 12): the core clock the VM
// actually gets (a chain of dependent adds, one per cycle on x86), the memory bandwidth it gets
// beside its neighbours (copies of a buffer far larger than L3), and how long waking a blocked
// thread on the other core takes (what a learner pays each time it hands a GEMM to its second
// thread; the hypervisor sets it). perf has no cycle counter in these VMs, and `cpu MHz` reports
// the nominal clock, not the boost.
// usage: cc -O2 -pthread -o probe scripts/machine-probe.c && ./probe   (scripts/machine-probe)
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + t.tv_nsec * 1e-9;
}

// 2^28 rounds of 16 dependent adds: the loop's own work runs beside the chain, so each round
// takes 16 cycles.
static double clock_ghz(void) {
  const uint64_t rounds = 1ull << 28;
  uint64_t x = 0, y = 1;
  double t0 = now();
  for (uint64_t i = 0; i < rounds; i++) {
#if defined(__x86_64__)
    __asm__ volatile(
        "add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\t"
        "add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\t"
        "add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\t"
        "add %1, %0\n\tadd %1, %0\n\tadd %1, %0\n\tadd %1, %0"
        : "+r"(x)
        : "r"(y));
#else
#error "the clock probe is written for x86-64"
#endif
  }
  double dt = now() - t0;
  if (x != rounds * 16) return 0;
  return rounds * 16 / dt * 1e-9;
}

static double copy_gbs(void) {
  const size_t n = 512u << 20;
  char *a = malloc(n), *b = malloc(n);
  if (!a || !b) return 0;
  memset(a, 1, n);
  memset(b, 2, n);
  double best = 0;
  for (int r = 0; r < 5; r++) {
    double t0 = now();
    memcpy(b, a, n);
    double dt = now() - t0;
    // read n + write n bytes
    if (2.0 * n / dt * 1e-9 > best) best = 2.0 * n / dt * 1e-9;
    a[r] = b[n - 1 - r];
  }
  free(a);
  free(b);
  return best;
}

// Two threads hand a turn back and forth through a mutex and a condition variable, each blocking
// in between: a round trip is two wake-ups.
static pthread_mutex_t turn_mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t turn_cv = PTHREAD_COND_INITIALIZER;
static int turn;
enum { HANDS = 20000 };

static void take_turns(int mine) {
  for (int i = 0; i < HANDS; i++) {
    pthread_mutex_lock(&turn_mu);
    while (turn != mine) pthread_cond_wait(&turn_cv, &turn_mu);
    turn = !mine;
    pthread_cond_signal(&turn_cv);
    pthread_mutex_unlock(&turn_mu);
  }
}

static void *other_side(void *arg) {
  (void)arg;
  take_turns(1);
  return NULL;
}

static double wake_us(void) {
  pthread_t t;
  turn = 0;
  if (pthread_create(&t, NULL, other_side, NULL) != 0) return 0;
  double t0 = now();
  take_turns(0);
  double dt = now() - t0;
  pthread_join(t, NULL);
  return dt / (2.0 * HANDS) * 1e6;
}

// The best of `runs` readings: the lowest for a time, the highest for a rate.
static double best(double (*probe)(void), int runs, int lowest) {
  double b = probe();
  for (int r = 1; r < runs; r++) {
    double v = probe();
    if (lowest ? v < b : v > b) b = v;
  }
  return b;
}

int main(void) {
  double ghz = best(clock_ghz, 3, 0);
  double gbs = copy_gbs();
  double wake = best(wake_us, 3, 1);
  printf("core clock %.2f GHz (dependent adds), memory %.1f GB/s (memcpy of 512 MB, read + write), "
         "wake-up %.1f us (a blocked thread woken from the other side); best of 3-5 each\n",
         ghz, gbs, wake);
  return 0;
}

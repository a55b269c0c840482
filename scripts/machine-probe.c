// The figures that tell cloud instances of one CPU model apart (issue 12): the core clock the VM
// actually gets (a chain of dependent adds, one per cycle on x86), the memory bandwidth it gets
// beside its neighbours (copies of a buffer far larger than L3), and how long waking a blocked
// thread on the other core takes (what a learner pays each time it hands a GEMM to its second
// thread; the hypervisor sets it). perf has no cycle counter in these VMs, and `cpu MHz` reports
// the nominal clock, not the boost. With `--peak` it prints instead the f32 FMA peak of one core
// and of two: what an update's GEMMs could reach at best (and whether the two vCPUs are two cores,
// each with its own FMA units, or one core's two hyper-threads).
// usage: cc -O2 -pthread -o probe scripts/machine-probe.c && ./probe [--peak]   (scripts/machine-probe)
#include <immintrin.h>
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

// 12 independent chains of 8-wide f32 FMAs, kept in registers: more chains than FMA units times
// their latency (2 x 4 cycles on Zen 3), so the units, not the chains, set the pace.
enum { FMA_ROUNDS = 400000000 };
static volatile float fma_sink;

__attribute__((target("avx2,fma"))) static void *fma_chains(void *arg) {
  (void)arg;
  __m256 b = _mm256_set1_ps(0.999999f), c = _mm256_set1_ps(1e-7f);
  __m256 a0 = b, a1 = b, a2 = b, a3 = b, a4 = b, a5 = b, a6 = b, a7 = b, a8 = b, a9 = b, a10 = b,
         a11 = b;
  for (long i = 0; i < FMA_ROUNDS; i++) {
#define FMA(x) x = _mm256_fmadd_ps(x, b, c);
    FMA(a0) FMA(a1) FMA(a2) FMA(a3) FMA(a4) FMA(a5) FMA(a6) FMA(a7) FMA(a8) FMA(a9) FMA(a10) FMA(a11)
#undef FMA
    // Keeps the compiler from folding the chains away.
    __asm__ volatile("" : "+x"(a0), "+x"(a1), "+x"(a2), "+x"(a3), "+x"(a4), "+x"(a5), "+x"(a6),
                     "+x"(a7), "+x"(a8), "+x"(a9), "+x"(a10), "+x"(a11));
  }
  __m256 s = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(a0, a1), _mm256_add_ps(a2, a3)),
                           _mm256_add_ps(_mm256_add_ps(a4, a5), _mm256_add_ps(a6, a7)));
  s = _mm256_add_ps(s, _mm256_add_ps(_mm256_add_ps(a8, a9), _mm256_add_ps(a10, a11)));
  float out[8];
  _mm256_storeu_ps(out, s);
  fma_sink = out[0];
  return NULL;
}

// GFLOP/s of `threads` threads running the chains at once (an FMA is two flops).
static double fma_gflops(int threads) {
  pthread_t t[2];
  double t0 = now();
  for (int i = 0; i < threads; i++)
    if (pthread_create(&t[i], NULL, fma_chains, NULL) != 0) return 0;
  for (int i = 0; i < threads; i++) pthread_join(t[i], NULL);
  return threads * (double)FMA_ROUNDS * 12 * 8 * 2 / (now() - t0) * 1e-9;
}
static double fma_one(void) { return fma_gflops(1); }
static double fma_two(void) { return fma_gflops(2); }

// The best of `runs` readings: the lowest for a time, the highest for a rate.
static double best(double (*probe)(void), int runs, int lowest) {
  double b = probe();
  for (int r = 1; r < runs; r++) {
    double v = probe();
    if (lowest ? v < b : v > b) b = v;
  }
  return b;
}

int main(int argc, char **argv) {
  if (argc > 1 && strcmp(argv[1], "--peak") == 0) {
    double one = best(fma_one, 2, 0), two = best(fma_two, 2, 0);
    printf("f32 FMA peak %.1f GFLOP/s on 1 thread, %.1f GFLOP/s on 2 (12 chains of 8-wide FMAs "
           "per thread); best of 2 each\n",
           one, two);
    return 0;
  }
  if (argc > 1) {
    fprintf(stderr, "usage: machine-probe [--peak]\n");
    return 2;
  }
  double ghz = best(clock_ghz, 3, 0);
  double gbs = copy_gbs();
  double wake = best(wake_us, 3, 1);
  printf("core clock %.2f GHz (dependent adds), memory %.1f GB/s (memcpy of 512 MB, read + write), "
         "wake-up %.1f us (a blocked thread woken from the other side); best of 3-5 each\n",
         ghz, gbs, wake);
  return 0;
}

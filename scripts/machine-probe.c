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

// 12 independent chains of f32 FMAs, kept in registers: more chains than FMA units times their
// latency (2 x 4 cycles on Zen 3, Zen 5 and Intel's AVX-512 cores), so the units, not the
// chains, set the pace. Two widths: 8 lanes (AVX2) and 16 (AVX-512). Which is faster is the
// machine's: Zen 4 splits a 16-wide FMA into two 8-wide halves (the same peak), Zen 5 and Xeons
// run it whole (twice the peak); the peak is the faster of the two, measured.
enum { FMA_ROUNDS = 400000000, CHAINS = 12 };
static volatile float fma_sink;

#define FMA_CHAINS(name, isa, vec, set1, fmadd, add, store, lanes)                             \
  __attribute__((target(isa))) static void *name(void *arg) {                                \
    (void)arg;                                                                                 \
    vec b = set1(0.999999f), c = set1(1e-7f);                                                  \
    vec a0 = b, a1 = b, a2 = b, a3 = b, a4 = b, a5 = b, a6 = b, a7 = b, a8 = b, a9 = b, a10 = b, \
        a11 = b;                                                                               \
    for (long i = 0; i < FMA_ROUNDS; i++) {                                                    \
      a0 = fmadd(a0, b, c); a1 = fmadd(a1, b, c); a2 = fmadd(a2, b, c);                        \
      a3 = fmadd(a3, b, c); a4 = fmadd(a4, b, c); a5 = fmadd(a5, b, c);                        \
      a6 = fmadd(a6, b, c); a7 = fmadd(a7, b, c); a8 = fmadd(a8, b, c);                        \
      a9 = fmadd(a9, b, c); a10 = fmadd(a10, b, c); a11 = fmadd(a11, b, c);                    \
      /* Keeps the compiler from folding the chains away. */                                   \
      __asm__ volatile("" : "+v"(a0), "+v"(a1), "+v"(a2), "+v"(a3), "+v"(a4), "+v"(a5),        \
                       "+v"(a6), "+v"(a7), "+v"(a8), "+v"(a9), "+v"(a10), "+v"(a11));          \
    }                                                                                          \
    vec s = add(add(add(a0, a1), add(a2, a3)), add(add(a4, a5), add(a6, a7)));                 \
    s = add(s, add(add(a8, a9), add(a10, a11)));                                               \
    float out[lanes];                                                                          \
    store(out, s);                                                                             \
    fma_sink = out[0];                                                                         \
    return NULL;                                                                               \
  }
FMA_CHAINS(fma_chains8, "avx2,fma", __m256, _mm256_set1_ps, _mm256_fmadd_ps, _mm256_add_ps,
           _mm256_storeu_ps, 8)
FMA_CHAINS(fma_chains16, "avx512f", __m512, _mm512_set1_ps, _mm512_fmadd_ps, _mm512_add_ps,
           _mm512_storeu_ps, 16)

// GFLOP/s of `threads` threads running `lanes`-wide chains at once (an FMA is two flops).
static int lanes = 8;
static double fma_gflops(int threads) {
  pthread_t t[2];
  void *(*chains)(void *) = lanes == 16 ? fma_chains16 : fma_chains8;
  double t0 = now();
  for (int i = 0; i < threads; i++)
    if (pthread_create(&t[i], NULL, chains, NULL) != 0) return 0;
  for (int i = 0; i < threads; i++) pthread_join(t[i], NULL);
  return threads * (double)FMA_ROUNDS * CHAINS * lanes * 2 / (now() - t0) * 1e-9;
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
    int width = 8;
    printf("8-wide (AVX2) f32 FMA: %.1f GFLOP/s on 1 thread, %.1f on 2\n", one, two);
    if (__builtin_cpu_supports("avx512f")) {
      lanes = 16;
      double one16 = best(fma_one, 2, 0), two16 = best(fma_two, 2, 0);
      printf("16-wide (AVX-512) f32 FMA: %.1f GFLOP/s on 1 thread, %.1f on 2\n", one16, two16);
      if (two16 > two) one = one16, two = two16, width = 16;
    } else {
      printf("16-wide (AVX-512) f32 FMA: none (the CPU has no avx512f)\n");
    }
    printf("f32 FMA peak %.1f GFLOP/s on 1 thread, %.1f GFLOP/s on 2 (%d-wide, the faster "
           "width; %d chains per thread, best of 2 each)\n",
           one, two, width, CHAINS);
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

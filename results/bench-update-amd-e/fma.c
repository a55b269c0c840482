// The cores' peak for results/bench-update-amd-e/profile.txt (gcc -O2 -mavx2 -mfma -pthread fma.c -o fma). FMA throughput: 12 independent 8-wide f32 FMA chains in registers per thread; GFLOP/s with 1 and 2 threads.
#include <immintrin.h>
#include <pthread.h>
#include <stdio.h>
#include <time.h>
#define ITERS 400000000L
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
static volatile float sink;
static void* work(void* arg){
  __m256 b=_mm256_set1_ps(0.999999f), c=_mm256_set1_ps(1e-7f);
  __m256 a0=b,a1=b,a2=b,a3=b,a4=b,a5=b,a6=b,a7=b,a8=b,a9=b,a10=b,a11=b;
  for(long it=0; it<ITERS; it++){
#define F(x) x=_mm256_fmadd_ps(x,b,c);
    F(a0)F(a1)F(a2)F(a3)F(a4)F(a5)F(a6)F(a7)F(a8)F(a9)F(a10)F(a11)
    __asm__ volatile("" : "+x"(a0),"+x"(a1),"+x"(a2),"+x"(a3),"+x"(a4),"+x"(a5),"+x"(a6),"+x"(a7),"+x"(a8),"+x"(a9),"+x"(a10),"+x"(a11));
  }
  __m256 s=_mm256_add_ps(_mm256_add_ps(_mm256_add_ps(a0,a1),_mm256_add_ps(a2,a3)),_mm256_add_ps(_mm256_add_ps(a4,a5),_mm256_add_ps(a6,a7)));
  s=_mm256_add_ps(s,_mm256_add_ps(_mm256_add_ps(a8,a9),_mm256_add_ps(a10,a11)));
  float o[8]; _mm256_storeu_ps(o,s); sink=o[0]; return 0;
}
int main(){
  for(int n=1;n<=2;n++){
    pthread_t t[2]; double t0=now();
    for(int i=0;i<n;i++) pthread_create(&t[i],0,work,0);
    for(int i=0;i<n;i++) pthread_join(t[i],0);
    double dt=now()-t0, flop=(double)n*ITERS*12*8*2;
    printf("%d thread(s): %.1f GFLOP/s (%.2f s)\n", n, flop/dt/1e9, dt);
  }
  return 0;
}

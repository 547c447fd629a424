/*
 * cpuid_avx2.c -- make a process see an AVX2-only x86-64 CPU (x86-64-v3: AVX2,
 * FMA, no AVX-512, no AMX, no AVX-VNNI), so that a peer engine picks the kernels
 * it would pick on an AMD Zen 1-3 or an Intel laptop.
 *
 * Why: `legible` lowers its own SIMD level with LEGIBLE_SIMD=avx2, but
 * onnxruntime (MLAS) chooses its kernels from CPUID and has no such switch, so
 * on an AVX-512 machine "legible avx2 vs onnxruntime" compares legible's AVX2
 * kernels with onnxruntime's AVX-512 ones. With this library preloaded
 * (LD_PRELOAD=.../cpuid_avx2.so), onnxruntime runs its AVX2 kernels instead:
 * the comparison an AVX2-only CPU would make (its instruction mix, not its
 * clock or its caches).
 *
 * How: Linux CPUID faulting (arch_prctl(ARCH_SET_CPUID, 0); the CPU or the
 * hypervisor must offer it: the `cpuid_fault` flag in /proc/cpuinfo). Every
 * CPUID instruction after the constructor below then raises SIGSEGV; the
 * handler runs the real CPUID with faulting briefly off, clears the AVX-512,
 * AMX and AVX-VNNI bits of leaf 7, and steps over the instruction. The
 * setting is inherited by threads and forks and reset by execve, where the
 * preload applies it again. What ran before the constructor (the dynamic
 * loader's own CPU detection, which picks glibc's memcpy variants) keeps the
 * real features.
 *
 * Build: cc -O2 -shared -fPIC -o cpuid_avx2.so cpuid_avx2.c
 * Check: CPUID_AVX2_VERBOSE=1 LD_PRELOAD=./cpuid_avx2.so python3 -c 'import onnxruntime'
 *        (prints how many CPUID calls it masked, at exit).
 */
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <cpuid.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#ifndef ARCH_SET_CPUID
#define ARCH_SET_CPUID 0x1012
#endif

static volatile unsigned long masked_calls;

static long set_cpuid(int enabled) { return syscall(SYS_arch_prctl, ARCH_SET_CPUID, enabled); }

/* Leaf 7 bits an AVX2-only CPU lacks. */
static void mask_leaf7(unsigned subleaf, unsigned *eax, unsigned *ebx, unsigned *ecx, unsigned *edx) {
    if (subleaf == 0) {
        /* EBX: AVX512F 16, DQ 17, IFMA 21, PF 26, ER 27, CD 28, BW 30, VL 31. */
        *ebx &= ~((1u << 16) | (1u << 17) | (1u << 21) | (1u << 26) | (1u << 27) | (1u << 28) | (1u << 30) |
                  (1u << 31));
        /* ECX: VBMI 1, VBMI2 6, VNNI 11, BITALG 12, VPOPCNTDQ 14. */
        *ecx &= ~((1u << 1) | (1u << 6) | (1u << 11) | (1u << 12) | (1u << 14));
        /* EDX: 4VNNIW 2, 4FMAPS 3, VP2INTERSECT 8, AMX-BF16 22, AVX512-FP16 23, AMX-TILE 24, AMX-INT8 25. */
        *edx &= ~((1u << 2) | (1u << 3) | (1u << 8) | (1u << 22) | (1u << 23) | (1u << 24) | (1u << 25));
    } else if (subleaf == 1) {
        /* EAX: AVX-VNNI 4, AVX512-BF16 5, AMX-FP16 21; EDX: AVX10 19. */
        *eax &= ~((1u << 4) | (1u << 5) | (1u << 21));
        *edx &= ~(1u << 19);
    }
}

static void on_sigsegv(int sig, siginfo_t *info, void *context) {
    ucontext_t *uc = (ucontext_t *)context;
    greg_t *r = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)r[REG_RIP];
    if (ip[0] != 0x0f || ip[1] != 0xa2) {
        /* Not a CPUID: a real fault. Fall back to the default action. */
        signal(sig, SIG_DFL);
        (void)info;
        return;
    }
    unsigned leaf = (unsigned)r[REG_RAX], subleaf = (unsigned)r[REG_RCX];
    unsigned eax, ebx, ecx, edx;
    set_cpuid(1);
    __cpuid_count(leaf, subleaf, eax, ebx, ecx, edx);
    set_cpuid(0);
    if (leaf == 7) {
        mask_leaf7(subleaf, &eax, &ebx, &ecx, &edx);
        masked_calls++;
    }
    /* CPUID writes the low 32 bits and zeroes the upper ones. */
    r[REG_RAX] = eax;
    r[REG_RBX] = ebx;
    r[REG_RCX] = ecx;
    r[REG_RDX] = edx;
    r[REG_RIP] += 2;
}

static void report(void) {
    if (getenv("CPUID_AVX2_VERBOSE"))
        fprintf(stderr, "cpuid_avx2: masked %lu CPUID leaf-7 calls in pid %d\n", masked_calls, getpid());
}

__attribute__((constructor)) static void cpuid_avx2_init(void) {
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_sigsegv;
    sa.sa_flags = SA_SIGINFO | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    if (sigaction(SIGSEGV, &sa, NULL) != 0 || set_cpuid(0) != 0) {
        fprintf(stderr, "cpuid_avx2: CPUID faulting is not available here (no cpuid_fault): cannot hide AVX-512\n");
        _exit(3);
    }
    atexit(report);
}

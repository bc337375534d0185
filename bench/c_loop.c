/* Example I of the paper as a plain C loop: the reference that phalanx's steady
 * run time is compared with (bench/run.py compiles it with gcc -O2 into bench/build/).
 *
 * N = 6 unicycles (m = 0.2 kg, J = 1 kg m^2, L = 0.1 m), complete-graph hexagon
 * potential (51) with squared target distances, controller (28) with the corrected
 * Gamma of (13) (u = M(theta) (H + v), M = Gamma^-1 in closed form), k1 = 15, k2 = 4,
 * e = z + int f (paper start), closed loop integrated with classical RK4 at dt = 0.01 s
 * for 30 s, the controller evaluated at every RK4 stage (the "continuous" loop).
 * Records the plant state and the command at every step, like phalanx's Trajectory.
 *
 * Built as a shared library (c_loop_run, called through ctypes so that C and phalanx are
 * timed alternately in one process); with -DC_LOOP_MAIN a program: c_loop [repeats]
 * prints JSON with the median and spread of seconds per run.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define N 6
#define NS 5 /* plant state per robot */
#define NY (N * NS + N * 2) /* plant + integral of f */

static const double m_ = 0.2, J_ = 1.0, L_ = 0.1, K1 = 15.0, K2 = 4.0;
static double D[N][N]; /* squared target distances */

/* Closed-loop vector field: y = (plant (N,5), integral (N,2)) -> dy; u (N,2) out. */
static void field(const double *y, double *dy, double *u) {
    double z[N][2], zd[N][2], c[N], s[N], f[N][2], fd[N][2];
    const double *I = y + N * NS;
    for (int i = 0; i < N; i++) {
        const double *p = y + i * NS;
        c[i] = cos(p[2]);
        s[i] = sin(p[2]);
        z[i][0] = p[0] + L_ * c[i];
        z[i][1] = p[1] + L_ * s[i];
        zd[i][0] = p[3] * c[i] - L_ * p[4] * s[i];
        zd[i][1] = p[3] * s[i] + L_ * p[4] * c[i];
    }
    for (int i = 0; i < N; i++) {
        double f0 = 0, f1 = 0, g0 = 0, g1 = 0;
        for (int j = 0; j < N; j++) {
            if (j == i) continue;
            double a0 = z[i][0] - z[j][0], a1 = z[i][1] - z[j][1];
            double b0 = zd[i][0] - zd[j][0], b1 = zd[i][1] - zd[j][1];
            double e = a0 * a0 + a1 * a1 - D[i][j];
            double ed = 2.0 * (a0 * b0 + a1 * b1);
            f0 += e * a0;
            f1 += e * a1;
            g0 += ed * a0 + e * b0;
            g1 += ed * a1 + e * b1;
        }
        f[i][0] = 4.0 * f0; f[i][1] = 4.0 * f1;
        fd[i][0] = 4.0 * g0; fd[i][1] = 4.0 * g1;
    }
    for (int i = 0; i < N; i++) {
        const double *p = y + i * NS;
        double e0 = z[i][0] + I[2 * i], e1 = z[i][1] + I[2 * i + 1];
        double ed0 = zd[i][0] + f[i][0], ed1 = zd[i][1] + f[i][1];
        double v0 = -fd[i][0] - K1 * ed0 - K2 * e0;
        double v1 = -fd[i][1] - K1 * ed1 - K2 * e1;
        double h0 = p[4] * zd[i][1], h1 = -p[4] * zd[i][0];
        double w0 = h0 + v0, w1 = h1 + v1;
        double F = m_ * (c[i] * w0 + s[i] * w1);
        double tau = J_ * (-s[i] * w0 + c[i] * w1) / L_;
        if (u) { u[2 * i] = F; u[2 * i + 1] = tau; }
        double *q = dy + i * NS;
        q[0] = p[3] * c[i];
        q[1] = p[3] * s[i];
        q[2] = p[4];
        q[3] = F / m_;
        q[4] = tau / J_;
        dy[N * NS + 2 * i] = f[i][0];
        dy[N * NS + 2 * i + 1] = f[i][1];
    }
}

static double potential(const double *y) {
    double z[N][2], F = 0;
    for (int i = 0; i < N; i++) {
        const double *p = y + i * NS;
        z[i][0] = p[0] + L_ * cos(p[2]);
        z[i][1] = p[1] + L_ * sin(p[2]);
    }
    for (int i = 0; i < N; i++)
        for (int j = i + 1; j < N; j++) {
            double a0 = z[i][0] - z[j][0], a1 = z[i][1] - z[j][1];
            double e = a0 * a0 + a1 * a1 - D[i][j];
            F += e * e;
        }
    return F;
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static void init_targets(void) {
    for (int i = 0; i < N; i++)
        for (int j = 0; j < N; j++) {
            double ai = 2 * M_PI * i / N, aj = 2 * M_PI * j / N;
            double dx = cos(ai) - cos(aj), dy = sin(ai) - sin(aj);
            D[i][j] = dx * dx + dy * dy;
        }
}

/* One run of Example I: `steps` RK4 steps of h from the paper's poses. Writes the plant
 * state (steps + 1, N, 5) and the command (steps + 1, N, 2) of every step into rec_plant
 * and rec_u, the final state into y_end (N * 7: plant then integral of f), and returns
 * the final potential F. */
double c_loop_run(int steps, double h, double *rec_plant, double *rec_u, double *y_end) {
    static const double poses[N][3] = {{0.6, -0.8, 0.3}, {0.9, 0.4, 2.0}, {-1.0, 1.0, -0.8},
                                       {-0.5, -0.2, 1.2}, {0.1, 0.9, -2.5}, {-0.7, -0.9, 0.5}};
    static int ready = 0;
    if (!ready) { init_targets(); ready = 1; }
    double y[NY], k1[NY], k2[NY], k3[NY], k4[NY], tmp[NY];
    memset(y, 0, sizeof y);
    for (int i = 0; i < N; i++)
        for (int k = 0; k < 3; k++) y[i * NS + k] = poses[i][k];
    for (int n = 0; n <= steps; n++) {
        memcpy(rec_plant + (size_t)n * N * NS, y, sizeof(double) * N * NS);
        field(y, k1, rec_u + (size_t)n * N * 2);
        if (n == steps) break;
        for (int k = 0; k < NY; k++) tmp[k] = y[k] + 0.5 * h * k1[k];
        field(tmp, k2, NULL);
        for (int k = 0; k < NY; k++) tmp[k] = y[k] + 0.5 * h * k2[k];
        field(tmp, k3, NULL);
        for (int k = 0; k < NY; k++) tmp[k] = y[k] + h * k3[k];
        field(tmp, k4, NULL);
        for (int k = 0; k < NY; k++) y[k] += h * (k1[k] + 2 * k2[k] + 2 * k3[k] + k4[k]) / 6.0;
    }
    if (y_end) memcpy(y_end, y, sizeof y);
    return potential(y);
}

#ifdef C_LOOP_MAIN
int main(int argc, char **argv) {
    int repeats = argc > 1 ? atoi(argv[1]) : 50;
    const int steps = 3000;
    double *rec_plant = malloc(sizeof(double) * (steps + 1) * N * NS);
    double *rec_u = malloc(sizeof(double) * (steps + 1) * N * 2);
    double *times = malloc(sizeof(double) * repeats);
    double F_end = 0;
    for (int r = 0; r < repeats; r++) {
        double t0 = now();
        F_end = c_loop_run(steps, 0.01, rec_plant, rec_u, NULL);
        times[r] = now() - t0;
    }
    qsort(times, repeats, sizeof(double), cmp);
    printf("{\"median_s\": %.9g, \"min_s\": %.9g, \"q25_s\": %.9g, \"q75_s\": %.9g, "
           "\"repeats\": %d, \"steps\": %d, \"F_start\": %.17g, \"F_end\": %.17g}\n",
           times[repeats / 2], times[0], times[repeats / 4], times[(3 * repeats) / 4], repeats,
           steps, potential(rec_plant), F_end);
    free(rec_plant); free(rec_u); free(times);
    return 0;
}
#endif

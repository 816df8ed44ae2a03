#include "motor_plant.h"

#include <math.h>
#include <string.h>

#define N 4 /* augmented [A B; 0 0] */

static void matmul(double out[N][N], double a[N][N], double b[N][N])
{
    double r[N][N];
    for (int i = 0; i < N; i++) {
        for (int j = 0; j < N; j++) {
            double s = 0;
            for (int k = 0; k < N; k++) {
                s += a[i][k] * b[k][j];
            }
            r[i][j] = s;
        }
    }
    memcpy(out, r, sizeof r);
}

/* exp(M) by scaling and squaring with a 20-term Taylor series. */
static void expm(double out[N][N], double m[N][N])
{
    double norm = 0;
    for (int i = 0; i < N; i++) {
        double row = 0;
        for (int j = 0; j < N; j++) {
            row += fabs(m[i][j]);
        }
        norm = row > norm ? row : norm;
    }
    int squarings = norm > 0.5 ? (int)ceil(log2(norm / 0.5)) : 0;
    double scale = ldexp(1.0, -squarings);
    double a[N][N], term[N][N], sum[N][N];
    for (int i = 0; i < N; i++) {
        for (int j = 0; j < N; j++) {
            a[i][j] = m[i][j] * scale;
            term[i][j] = sum[i][j] = (i == j);
        }
    }
    for (int k = 1; k <= 20; k++) {
        matmul(term, term, a);
        for (int i = 0; i < N; i++) {
            for (int j = 0; j < N; j++) {
                term[i][j] /= k;
                sum[i][j] += term[i][j];
            }
        }
    }
    for (int s = 0; s < squarings; s++) {
        matmul(sum, sum, sum);
    }
    memcpy(out, sum, sizeof sum);
}

int motor_plant_retune(motor_plant_t *m, const motor_params_t *p, double h)
{
    double x[3];
    memcpy(x, m->x, sizeof x);
    motor_plant_t next;
    if (motor_plant_init(&next, p, h) != 0) {
        return -1;
    }
    memcpy(next.x, x, sizeof x);
    *m = next;
    return 0;
}

int motor_plant_init(motor_plant_t *m, const motor_params_t *p, double h)
{
    if (!(p->J > 0 && p->R > 0 && p->L > 0 && p->K2 > 0 && p->b >= 0 && p->K1 >= 0 && h > 0)) {
        return -1;
    }
    double a[N][N] = {
        {-p->R / p->L, -p->K1 / p->L, 0, 1.0 / p->L},
        {p->K2 / p->J, -p->b / p->J, 0, 0},
        {0, 1, 0, 0},
        {0, 0, 0, 0},
    };
    for (int i = 0; i < N; i++) {
        for (int j = 0; j < N; j++) {
            a[i][j] *= h;
        }
    }
    double e[N][N];
    expm(e, a);
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            m->Ad[i][j] = e[i][j];
        }
        m->Bd[i] = e[i][3];
        m->x[i] = 0;
    }
    return 0;
}

void motor_plant_step(motor_plant_t *m, double u)
{
    double x[3];
    for (int i = 0; i < 3; i++) {
        x[i] = m->Ad[i][0] * m->x[0] + m->Ad[i][1] * m->x[1] + m->Ad[i][2] * m->x[2] + m->Bd[i] * u;
    }
    memcpy(m->x, x, sizeof x);
}

/* DC motor of motorid.motor, integrated with the exact zero-order hold at a fixed sub-step.
 *
 *   L di/dt = u - R i - K1 w,   J dw/dt = K2 i - b w,   dtheta/dt = w
 */
#ifndef MOTORID_MOTOR_PLANT_H
#define MOTORID_MOTOR_PLANT_H

typedef struct {
    double J, b, R, L, K1, K2; /* SI units, as motorid.motor.DCMotor */
} motor_params_t;

typedef struct {
    double Ad[3][3]; /* exp(A h) */
    double Bd[3];    /* int_0^h exp(A s) ds B, input column */
    double x[3];     /* [i (A), w (rad/s), theta (rad)] */
} motor_plant_t;

/* Discretise with sub-step h seconds; returns 0, or -1 for non-physical parameters. */
int motor_plant_init(motor_plant_t *m, const motor_params_t *p, double h);

/* New parameters at the same sub-step, keeping the state (a plant that drifts); returns 0,
 * or -1 (and the plant as it was) for non-physical parameters. */
int motor_plant_retune(motor_plant_t *m, const motor_params_t *p, double h);

/* Advance one sub-step with armature voltage u held constant. */
void motor_plant_step(motor_plant_t *m, double u);

#endif

/* HydraulicDrive: sizes and value references (the same in FMI2.xml and FMI3.xml). */
#ifndef HYDRAULIC_DRIVE_CONFIG_H
#define HYDRAULIC_DRIVE_CONFIG_H

#define MODEL_NAME "HydraulicDrive"
#define INSTANTIATION_TOKEN "{6f1c2a8e-3b7d-4c52-9a0e-1d5f4b2c7e31}"

enum {
    VR_TIME_ = 0,
    VR_U,
    VR_GAMMA,
    VR_P,
    VR_OMEGA,
    VR_PHI,
    VR_DER_GAMMA,
    VR_DER_P,
    VR_DER_OMEGA,
    VR_DER_PHI,
    VR_GAMMA_LIMITED,
    VR_P_LIMITED,
    VR_Z_GAMMA,
    VR_Z_P,
    VR_E,
    VR_V,
    VR_G,
    VR_Q,
    VR_L,
    VR_J,
    VR_B,
    VR_D1,
    VR_D2,
    VR_T_G,
    VR_K,
    VR_SOLVER_STEP_,
    N_VARIABLES_
};

#define N_VARIABLES N_VARIABLES_
#define N_STATES 4
#define N_EVENT_INDICATORS 2
#define N_MODES 2
#define VR_TIME VR_TIME_
#define INPUT_RANGES {{VR_U, -10.0, 10.0}}
#define VR_SOLVER_STEP VR_SOLVER_STEP_

#endif
